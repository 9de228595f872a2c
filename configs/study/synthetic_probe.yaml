# Probe of the zero-flow collapse (seed pair 2/3 collapses in the default recipe): 300 of the 600 steps.
base: configs/experiments/synthetic_selfsup.yaml
seeds: [[2, 3]]
max_steps: 300
settings:
  default: {}
  detach_all: {detach_steps: 600}
  sf_smooth_200: {loss: {sf_smooth_weight: 200.0}}
  no_point: {loss: {point_weight: 0.0}}
  input_res: {loss: {photometric_resolution: input}}
common: {run: {eval_every: 75}}
