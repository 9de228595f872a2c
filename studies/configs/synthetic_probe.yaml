# Probe of the zero-flow collapse of the synthetic recipe with the seed pair that collapses
# (run.seed 2, loader seed 3), 300 of the 600 steps, 1 thread per run (docs/results.md, the study):
#   .venv/bin/python studies/selfsup_study.py --study studies/configs/synthetic_probe.yaml \
#       --shards results/synthetic/shards --out results/study/probe --final-set "" --parallel 2
# Runs that share the first 150 steps (detach 150 vs the whole run) are identical up to step 150.
base: ../../configs/experiments/synthetic_selfsup.yaml
seeds: [[2, 3]]
max_steps: 300
common: {run: {eval_every: 75}}
settings:
  default: {detach_steps: 150}
  detach_all: {detach_steps: 600}
  input_res: {loss: {photometric_resolution: input}, detach_steps: 150}
  input_res_detach_all: {loss: {photometric_resolution: input}, detach_steps: 600}
  sf_smooth_200: {loss: {sf_smooth_weight: 200.0}, detach_steps: 150}
  no_point: {loss: {point_weight: 0.0}, detach_steps: 150}
  warmup_100: {schedule: {warmup_steps: 100}, detach_steps: 150}
