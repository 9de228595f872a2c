# Multi-Mono-SF semi-supervised fine-tuning, stage 2 (paper Sec. 4 and supplementary; released losses.py Loss_SceneFlow_SemiSupFinetune_Multi, datasets/kitti_comb_mnsf_multiframe.py;
# released scripts/ft_2nd_stage.sh with the loss bug fixed).
# Stage 2: KITTI 2015 all 200 ids, no validation,
# alternating with raw clips of all 32 KITTI split drives. Loaded strictly by `mmsf finetune --config`
# (mmsf.training.config.FinetuneConfig); the model comes from --init.

# KITTI 2015 clips (frames 07..11 + GT): crop 370x1224, then a random crop of scale [0.94, 1] resized to
# 256x832; GT maps are cropped, not resized; no flip.
kitti_data:
  frames: 5
  height: 256
  width: 832
  crop_hw: [370, 1224]
  augment: true
  photometric_p: 0.5
  scale_range: [0.94, 1.0]
  max_translation: 0.07
  flip_p: 0.0
  shuffle_buffer: 32         # per worker; a raw KITTI sample is ~14 MB (16 PNGs), shards already mix drives
  batch_size: 1
  num_workers: 4
  output: uint8           # workers hand over uint8 + tables; normalised on the GPU
  resampled: true
  epoch_samples: 200
  strict: false
  seed: 4

# KITTI raw clips (all 32 drives), with flips.
raw_data:
  frames: 5
  height: 256
  width: 832
  crop_hw: [370, 1224]
  augment: true
  photometric_p: 0.5
  scale_range: [0.94, 1.0]
  max_translation: 0.07
  flip_p: 0.5
  shuffle_buffer: 32         # per worker; a raw KITTI sample is ~14 MB (16 PNGs), shards already mix drives
  batch_size: 1
  num_workers: 4
  output: uint8           # workers hand over uint8 + tables; normalised on the GPU
  resampled: true
  epoch_samples: 7495
  strict: false
  seed: 3

val_data: null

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

finetune_loss:            # mmsf.losses.FinetuneLossConfig (released losses.py, Loss_SceneFlow_SemiSupFinetune_Multi)
  scale_weights: [4.0, 2.0, 1.0, 1.0]
  baseline: 0.54

optimizer:
  lr: 4.0e-5
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0.0

schedule:                 # 45k iterations, halved at 10k, 20k, 30k, 35k, 40k (supplementary)
  total_steps: 45000
  milestones: [10000, 20000, 30000, 35000, 40000]
  gamma: 0.5

detach_steps: 0           # the released fine-tuning runs at epochs > 2: no detaching

run:
  seed: 1
  log_interval: 100
  ckpt_interval: 1000
  val_interval: 0         # no validation in stage 2
  val_clips: null
  image_every: 2000
  amp: null
  channels_last: null
