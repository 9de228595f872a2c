# Training in the wild on curated WSVD stereo videos (supplementary "Self-Supervised Learning in the
# Wild": "Given the pre-trained model on KITTI, we further train the model on this curated dataset for
# 300k iteration steps"; released --calculate_disparity_scale). Run as
#   mmsf train --config configs/experiments/wild_kitti.yaml --init <KITTI self-supervised final.ckpt>
#       --train-shards <curate-wsvd shards> --out DIR
# The supplementary gives no other numbers: input size, loader and optimiser are the KITTI recipe's
# (kitti_selfsup.yaml); the milestones keep the paper's 150/250/300/350-of-400 shape.

model:
  preset: wild            # mmsf + layer-normalised disparity logits (released --calculate_disparity_scale)
  overrides: {}

train_data:               # mmsf.data.loading.loader.LoaderConfig
  frames: 5               # one 5-frame clip = 3 triplets
  height: 256             # network input 256 x 832
  width: 832
  crop_hw: null           # web videos come in every size: resized (the fit absorbs the width scaling)
  augment: true           # flip (p 0.5, with left/right swap), scale [0.93, 1], translation, photometric
  photometric_p: 0.5
  scale_range: [0.93, 1.0]
  max_translation: 0.07
  flip_p: 0.5
  shuffle_buffer: 32         # per worker; a waiting sample is only its tar offsets (lazy reader)
  batch_size: 1           # the paper: one clip per iteration
  num_workers: 8
  output: uint8           # workers hand over uint8 + tables; normalised on the GPU
  resampled: true         # endless shard resampling: every DDP rank steps equally
  epoch_samples: 11600    # ~58k curated training images (supplementary) / 5 frames per clip
  strict: false           # skip (and count) undecodable clips
  seed: 2

val_data:                 # the 7 validation drives: resize only, one pass
  frames: 5
  height: 256
  width: 832
  crop_hw: null
  augment: false
  photometric_p: 0.0
  scale_range: [1.0, 1.0]
  max_translation: 0.0
  flip_p: 0.0
  shuffle_buffer: 0
  batch_size: 1
  num_workers: 4
  output: uint8           # workers hand over uint8 + tables; normalised on the GPU
  resampled: false
  epoch_samples: null
  strict: true
  seed: 0

loss:                     # mmsf.losses.SelfSupLossConfig (paper Sec. 3.3; released losses.py)
  photometric: occ_census
  occlusion: disocclusion
  scale_weights: [4.0, 2.0, 1.0, 1.0]
  disp_smooth_weight: 0.1
  point_weight: 0.2
  sf_smooth_weight: 1000.0
  smooth_beta: 150.0
  census_border: 3
  official_border_propagation: false
  # The in-the-wild switch: the disparity term sees a * d + b per stereo pair (least squares against the
  # network's own left -> right flow); the scene-flow terms use the normalised d with the assumed camera.
  disparity_fit: true
  fit_min_pixels: 64
  # The released pseudo disparity and fit: from a KITTI model the network's own stereo flow is good
  # (Fl 19 %). The synthetic recipe's alternatives (README "Deviations"): sgbm / ratio, and the model
  # override disparity_normalization_mode: mean.
  pseudo_disparity: network
  disparity_fit_mode: affine

optimizer:                # Adam, torch defaults, no weight decay (supplementary)
  lr: 2.0e-4
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0.0

schedule:                 # 300k iterations (supplementary); the paper's milestones shape (150/400 ...) scaled
  total_steps: 300000
  milestones: [112500, 187500, 225000, 262500]
  gamma: 0.5

detach_steps: 0           # starts from the trained KITTI model's disparity decoder

run:
  seed: 1
  log_interval: 100
  ckpt_interval: 1000     # a crash loses at most 1000 steps (~5 min on one GPU)
  val_interval: 0         # no validation split of the curated videos (train without --val-shards)
  val_clips: null
  image_every: 2000
  amp: null               # bf16 autocast on CUDA, off on CPU
  channels_last: null
