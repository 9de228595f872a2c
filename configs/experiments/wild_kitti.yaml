# Training in the wild on curated WSVD stereo videos (supplementary "Self-Supervised Learning in the
# Wild": "Given the pre-trained model on KITTI, we further train the model on this curated dataset for
# 300k iteration steps"; released --calculate_disparity_scale). Run as
#   mmsf train --config configs/experiments/wild_kitti.yaml --init <KITTI self-supervised final.ckpt>
#       --train-shards <curate-wsvd shards> --out DIR
# The supplementary gives no other numbers: input size, loader and optimiser are the KITTI recipe's
# (kitti_selfsup.yaml); the milestones keep the paper's 150/250/300/350-of-400 shape.
base: kitti_selfsup.yaml

model:
  preset: wild            # mmsf + layer-normalised disparity logits (released --calculate_disparity_scale)

train_data:
  crop_hw: null           # web videos come in every size: resized (the fit absorbs the width scaling)
  epoch_samples: 11600    # ~58k curated training images (supplementary) / 5 frames per clip

loss:
  # The in-the-wild switch: the disparity term sees a * d + b per stereo pair (least squares against the
  # network's own left -> right flow); the scene-flow terms use the normalised d with the assumed camera.
  disparity_fit: true
  fit_min_pixels: 64
  # The released pseudo disparity and fit: a model trained on KITTI has a usable stereo flow of its own.
  # The synthetic recipe's alternatives (docs/deviations.md): sgbm / ratio, and the model override
  # disparity_normalization_mode: mean.
  pseudo_disparity: network
  disparity_fit_mode: affine

schedule:                 # 300k iterations (supplementary); the paper's milestones shape (150/400 ...) scaled
  total_steps: 300000
  milestones: [112500, 187500, 225000, 262500]

detach_steps: 0           # starts from the trained KITTI model's disparity decoder

run:
  val_interval: 0         # no validation split of the curated videos (train without --val-shards)
