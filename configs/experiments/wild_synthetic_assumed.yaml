# Reference for training in the wild (wild_synthetic.yaml, which starts from this file): the same run on
# the same curated shards, from the same self-supervised model, for the same steps, but with the plain
# network and loss and the shards' assumed camera (0.54 m, f = 700 px) for every video.

model:
  preset: mmsf            # the plain network: disparity in pixels of the assumed camera
  overrides: {}

train_data:               # mmsf.data.loading.loader.LoaderConfig
  frames: 5
  height: 64
  width: 96
  crop_hw: null
  augment: true
  photometric_p: 0.5
  scale_range: [0.93, 1.0]
  max_translation: 0.07
  flip_p: 0.5
  shuffle_buffer: 20
  batch_size: 1
  num_workers: 1
  resampled: true
  epoch_samples: 12       # the curated synthetic set holds a dozen 5-frame sequences
  strict: true
  seed: 2

val_data:                 # unused: the curated videos have no validation split (no --val-shards)
  frames: 5
  height: 64
  width: 96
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

loss:                     # mmsf.losses.SelfSupLossConfig
  photometric: occ_census
  occlusion: disocclusion
  scale_weights: [4.0, 2.0, 1.0, 1.0]
  disp_smooth_weight: 0.1
  point_weight: 0.2
  sf_smooth_weight: 1000.0
  smooth_beta: 150.0
  census_border: 3
  official_border_propagation: false
  outer_flow_weight: 1.0  # as the synthetic self-supervised recipe (docs/deviations.md)
  # Off: the disparity term and the geometry use the shards' assumed
  # 0.54 m baseline and f = 700 px (meta.json assumed_intrinsics), whatever the real camera.
  disparity_fit: false
  fit_min_pixels: 64

optimizer:
  # Lower than the self-supervised recipe's (docs/results.md): from a trained model, a smaller rate
  # keeps the depth where the initialising model has it while still teaching flow.
  lr: 5.0e-5
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0.0

schedule:
  total_steps: 24
  milestones: [18]
  gamma: 0.5

detach_steps: 24          # the whole run, as the synthetic self-supervised recipe (docs/results.md)

run:
  seed: 1
  log_interval: 4
  ckpt_interval: 8
  val_interval: 0
  val_clips: null
  image_every: 0
  amp: null
  channels_last: null
