# The released self-supervised training exactly (visinf/multi-mono-sf scripts/train_selfsup.sh): the
# `official` network with every quirk of the released code and the released loss conventions
# (mmsf.losses.RELEASED_SELFSUP_LOSS, checked against the released implementation's own loss values).
# Everything else is kitti_selfsup.yaml.
# Loaded strictly by `mmsf train --config` (mmsf.training.config.ExperimentConfig): unknown or missing
# keys are errors. Shard directories, output directory and device come from the command line.
base: kitti_selfsup.yaml

model:
  preset: official        # the released network, weight-compatible with its checkpoints

loss:                     # = RELEASED_SELFSUP_LOSS (released losses.py)
  official_border_propagation: true   # the census zeroes the mask border in place (leaks into sf terms)
  released_disparity_warp: true       # right image sampled at u - d (W - 1)
  inside_tolerance: 0.0               # reconstructions kept where the ones-map is >= 1.0 exactly
