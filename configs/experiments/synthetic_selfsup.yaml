# Self-supervised training on the embedded synthetic world (configs/pipeline.yaml), sized for a 2-core
# CPU: the paper's recipe (model, loss, optimizer, schedule shape) at half the synthetic resolution
# (128x416 rendered -> 64x208 network input) and 600 of the paper's 400k iterations. Loaded strictly by
# `mmsf train --config` (mmsf.training.config.ExperimentConfig).

model:
  preset: mmsf
  # The scene-flow output layers start at 0.1 x their MSRA weights (docs/deviations.md): with the
  # released initialisation the untrained flow is several times the true length and a short run can
  # overshoot and never recover.
  overrides: {sceneflow_init_scale: 0.1}

train_data:               # mmsf.data.loading.loader.LoaderConfig
  frames: 5
  height: 64
  width: 208
  crop_hw: null           # the synthetic frames are already KITTI-cropped; scale/translation still apply
  augment: true
  photometric_p: 0.5
  scale_range: [0.93, 1.0]
  max_translation: 0.07
  flip_p: 0.5
  shuffle_buffer: 100
  batch_size: 1
  num_workers: 1
  resampled: true
  epoch_samples: 75       # a data epoch, in clips
  strict: true            # synthetic shards are never corrupt: fail loudly
  seed: 2

val_data:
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

loss:                     # mmsf.losses.SelfSupLossConfig: the paper's loss + the outer-flow term
  photometric: occ_census
  occlusion: disocclusion
  scale_weights: [4.0, 2.0, 1.0, 1.0]
  disp_smooth_weight: 0.1
  point_weight: 0.2
  sf_smooth_weight: 1000.0
  smooth_beta: 150.0
  census_border: 3
  official_border_propagation: false
  # Not in the paper (docs/deviations.md): also train the two outer flows of each clip. The released
  # loss never trains the last step's forward flow, which evaluation reports; in a run this short the
  # decoder cannot yet tell the directions apart, so that output would mirror the backward flow.
  outer_flow_weight: 1.0

optimizer:
  lr: 2.0e-4
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0.0

schedule:                 # the paper's milestones at 150/400, 250/400, 300/400, 350/400 of the run
  total_steps: 600
  milestones: [225, 375, 450, 525]
  gamma: 0.5

# The whole run (paper: "the first 2 epochs", which would be 150 steps here; docs/results.md): once the
# scene-flow loss's gradient reaches the disparity, runs this short can fall into zero scene flow.
detach_steps: 600

run:
  seed: 1
  log_interval: 10
  ckpt_interval: 100
  val_interval: 150
  val_clips: 16
  image_every: 100
  amp: null
  channels_last: null
  # learning curve on the 7 held-out KITTI 2015-style ids (the train rule passes --eval-shards): D1/Fl/SF
  # (and the middle-step Fl) at step 0 and every 150 steps -> train_log.jsonl, TensorBoard,
  # learning_curve.png
  eval_every: 150
  eval_images: 7
  eval_diagnostics: true
