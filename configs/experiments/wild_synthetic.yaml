# Training in the wild on the curated synthetic stereo videos (`mmsf synth-wsvd --calibration random`,
# then `mmsf curate-wsvd`), sized for the main command's CPU time: the supplementary's recipe
# ("Self-Supervised Learning in the Wild": from a trained model, on curated web stereo videos, with the
# normalised disparity and the per-pair disparity scale fit) at the videos' own 96x64 resolution for a
# few dozen steps instead of 300k. It shows that the stage runs and what it does to the metrics, not what
# full training gives. Initialised with `mmsf train --init` from the self-supervised model.
# The run is its reference wild_synthetic_assumed.yaml (the assumed 0.54 m / f = 700 px geometry) with
# the normalised disparity, the convention camera and the disparity scale fit.
base: wild_synthetic_assumed.yaml

model:
  preset: wild            # mmsf + normalised disparity logits (disparity up to scale)
  # Only the per-image mean of the logit is normalised, not its spread (docs/deviations.md): the
  # released layer norm moves the initialising model's depth far from where it was before any step.
  # convention_focal_per_width: the camera it trains and runs with is f = 0.58 W (KITTI's f/W) instead
  # of the shards' 700 px, which is 7.3 W at the videos' 96 px (docs/deviations.md).
  overrides: {disparity_normalization_mode: mean, convention_focal_per_width: 0.5809}

loss:
  # The in-the-wild switch: the disparity term sees a * d + b per stereo pair; the scene-flow terms use
  # the normalised d with the assumed camera.
  disparity_fit: true
  # a from a 1-D search of the disparity term's own photometric loss, b = 0 (docs/deviations.md): the
  # self-supervised model's stereo flow is too short to serve as the pseudo disparity, and a scale
  # fitted against block matching is not the term's optimum.
  disparity_fit_mode: search
