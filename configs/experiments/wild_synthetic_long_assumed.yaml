# Reference for the long training in the wild (wild_synthetic_long.yaml): wild_synthetic_assumed.yaml
# for the same 96 steps.
base: wild_synthetic_assumed.yaml

schedule:
  total_steps: 96
  milestones: [72]

detach_steps: 96          # the whole run, as the synthetic self-supervised recipe (docs/results.md)

run:
  log_interval: 20
  ckpt_interval: 60
