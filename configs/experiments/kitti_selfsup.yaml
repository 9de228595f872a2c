# Multi-Mono-SF self-supervised training on the KITTI split (25 train / 7 val drives), the paper's recipe
# (Sec. 4.1 and supplementary "Implementation Details"; released scripts/train_selfsup.sh).
# Loaded strictly by `mmsf train --config` (mmsf.training.config.ExperimentConfig): unknown or missing
# keys are errors. Shard directories, output directory and device come from the command line.

model:
  preset: mmsf            # the paper's network with the released quirks fixed (`official` reproduces them)
  overrides: {}

train_data:               # mmsf.data.loading.loader.LoaderConfig
  frames: 5               # one 5-frame clip = 3 triplets
  height: 256             # network input 256 x 832
  width: 832
  crop_hw: [370, 1224]    # dataset-level random crop before the scale augmentation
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
  epoch_samples: 6330     # one data epoch = 6,330 clips (the released sampler's epoch)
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

optimizer:                # Adam, torch defaults, no weight decay (supplementary)
  lr: 2.0e-4
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0.0

schedule:                 # 400k iterations, halved at 150k, 250k, 300k, 350k (supplementary)
  total_steps: 400000
  milestones: [150000, 250000, 300000, 350000]
  gamma: 0.5

detach_steps: 12660       # "first 2 epochs" = 2 x 6,330 clips (paper Sec. 3.4; released losses.py, Loss_SceneFlow_SelfSup_Multi)

run:
  seed: 1
  log_interval: 100
  ckpt_interval: 1000     # a crash loses at most 1000 steps
  val_interval: 6330      # once per data epoch, as the released code
  val_clips: null         # all 1,165 validation clips
  image_every: 2000
  amp: null               # bf16 autocast on CUDA and on CPUs with native bf16
  channels_last: null
