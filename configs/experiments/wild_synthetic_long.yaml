# The long pipeline's training in the wild (configs/pipeline_long.yaml): wild_synthetic.yaml for 96
# instead of 24 steps (8 passes over its dozen curated clips), the milestone scaled. Measured from the
# long self-supervised model (one run each, README "Results"): 96 steps Fl 63.56, EPE 8.2 px; 240 steps
# Fl 67.49 with the flow diverging on 4 of the 6 held-out videos (EPE 211 px; at lr 2.5e-5: 57.6 px). A layer-
# normalised disparity forces every decoding level's logit to one fixed mean and spread, which the
# initialising model's intermediate levels are far from; the network needs steps to adapt (README
# "Results"). `wild_synthetic_long_assumed.yaml` is its assumed-camera reference.

model:
  preset: wild            # mmsf + normalised disparity logits (disparity up to scale)
  # Only the per-image mean of the logit is normalised, not its spread (README "Deviations"): measured
  # on the held-out videos before any step, the released layer norm moves the initialising model's
  # abs rel from 0.31 to 0.61, this to 0.36.
  # convention_focal_per_width: the camera it trains and runs with is f = 0.58 W (KITTI's f/W) instead
  # of the shards' 700 px, which is 7.3 W at the videos' 96 px (README "Deviations"): measured over 3 runs
  # of 24 steps, Fl 72.00 against 72.87 (the model before: 72.64).
  overrides: {disparity_normalization_mode: mean, convention_focal_per_width: 0.5809}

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
  outer_flow_weight: 1.0  # as the synthetic self-supervised recipe (README "Deviations")
  # The in-the-wild switch: the disparity term sees a * d + b per stereo pair; the scene-flow terms use
  # the normalised d with the assumed camera.
  disparity_fit: true
  fit_min_pixels: 64
  # a from a 1-D search of the disparity term's own photometric loss, b = 0 (README "Deviations"): the
  # self-supervised model's stereo flow is too short to serve as the pseudo disparity, and a scale
  # fitted against block matching is not the term's optimum; measured over 5 seeds on the held-out
  # videos: abs rel 0.310 (search), 0.360 (block matching + median ratio), 0.335 (assumed camera).
  disparity_fit_mode: search

optimizer:
  lr: 5.0e-5              # as wild_synthetic.yaml
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0.0

schedule:
  total_steps: 96
  milestones: [72]
  gamma: 0.5

detach_steps: 96           # the whole run, as the synthetic self-supervised recipe (README "Results")

run:
  seed: 1
  log_interval: 20
  ckpt_interval: 60
  val_interval: 0
  val_clips: null
  image_every: 0
  amp: null
  channels_last: null
