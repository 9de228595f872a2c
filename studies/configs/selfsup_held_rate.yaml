# The main command's self-supervised recipe with its rate held at 2e-4 for 1500 steps (its schedule
# halves the rate from step 225 on): does the full training set leave the plateau in which the moving
# objects keep the background's motion, as the one clip of studies/configs/memorise_long.yaml does after
# about 800 steps? The learning curve's third panel (D1-fg, Fl-fg) answers it (docs/results.md).
#   .venv/bin/python -m mmsf train --config studies/configs/selfsup_held_rate.yaml --out results/study/held_rate \
#     --threads 2 --train-shards results/synthetic/shards/train --val-shards results/synthetic/shards/val \
#     --eval-shards results/synthetic/shards/kitti2015_val
base: ../../configs/experiments/synthetic_selfsup.yaml
schedule:
  total_steps: 1500
  milestones: [1200, 1350]
  gamma: 0.5
detach_steps: 1500
run:
  val_interval: 0
  image_every: 300
