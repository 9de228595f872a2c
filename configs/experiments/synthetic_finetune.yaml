# Semi-supervised fine-tuning on the synthetic world's KITTI 2015-layout set, sized for a 2-core CPU
# (64x208 network input, 200 iterations; the paper's 45k-step schedule shape and learning rate; a
# higher rate can collapse the finest disparity, docs/results.md).
# Loaded strictly by `mmsf finetune --config` (mmsf.training.config.FinetuneConfig).

kitti_data:               # KITTI 2015-style clips with GT; no flip (released augmentations.py, Augmentation_SceneFlow_Finetuning_MultiFrame)
  frames: 5
  height: 64
  width: 208
  crop_hw: null           # the synthetic frames are already KITTI-cropped
  augment: true
  photometric_p: 0.5
  scale_range: [0.94, 1.0]  # GT is cropped to the same whole-pixel window
  max_translation: 0.07
  flip_p: 0.0
  shuffle_buffer: 40
  batch_size: 1
  num_workers: 1
  resampled: true
  epoch_samples: 33       # the synthetic set's train ids
  strict: true
  seed: 4

raw_data:                 # raw clips, with flips
  frames: 5
  height: 64
  width: 208
  crop_hw: null
  augment: true
  photometric_p: 0.5
  scale_range: [0.94, 1.0]
  max_translation: 0.07
  flip_p: 0.5
  shuffle_buffer: 100
  batch_size: 1
  num_workers: 1
  resampled: true
  epoch_samples: 100
  strict: true
  seed: 3

val_data:                 # the held-out ids present in the synthetic set: resize only
  frames: 5
  height: 64
  width: 208
  crop_hw: null
  augment: false
  photometric_p: 0.0
  scale_range: [1.0, 1.0]
  max_translation: 0.0
  flip_p: 0.0
  shuffle_buffer: 0
  batch_size: 1
  num_workers: 0
  resampled: false
  epoch_samples: null
  strict: true
  seed: 0

loss:
  photometric: occ_census
  occlusion: disocclusion
  scale_weights: [4.0, 2.0, 1.0, 1.0]
  disp_smooth_weight: 0.1
  point_weight: 0.2
  sf_smooth_weight: 1000.0
  smooth_beta: 150.0
  census_border: 3
  official_border_propagation: false

finetune_loss:
  scale_weights: [4.0, 2.0, 1.0, 1.0]
  baseline: 0.54
  # Not in the paper (docs/deviations.md): the plain end-point error as the flow penalty. The released
  # (e + 0.01)^0.4 pulls a 12 px error a tenth as hard as a 0.3 px one, so in 200 steps the moving
  # objects (5 % of the pixels, the largest errors) are never fitted.
  flow_penalty: epe

optimizer:
  lr: 4.0e-5
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0.0

schedule:                 # the paper's 10/45, 20/45, 30/45, 35/45, 40/45 milestones
  total_steps: 200
  milestones: [44, 89, 133, 156, 178]
  gamma: 0.5

detach_steps: 0

run:
  seed: 1
  log_interval: 10
  ckpt_interval: 50
  val_interval: 100
  val_clips: null
  image_every: 50
  amp: null
  channels_last: null
