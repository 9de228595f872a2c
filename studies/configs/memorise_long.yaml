# The memorisation study's long runs (studies/memorise.py): does the network pick the moving objects up
# after many more steps than the main command's 600? The same scene and recipe as memorise.yaml, at the
# main command's 64x208, with the rate held at 2e-4 (no milestones) so that length alone changes.
#   .venv/bin/python studies/memorise.py --study studies/configs/memorise_long.yaml --out results/study/memorise_long
base: configs/experiments/synthetic_selfsup.yaml
world: {seed: 0, drives: 10, frames: 40, kitti2015: 40, height: 128, width: 416}  # configs/pipeline.yaml
scene: 4
first_frame: 7
sizes: [[64, 208]]
steps: 1500
eval_every: 100
settings:
  recipe_long: {schedule: {total_steps: 1500, milestones: []}, detach_steps: 1500}
  supervised_epe_long: {objective: supervised_epe, schedule: {total_steps: 1500, milestones: []}}
  supervised_long: {objective: supervised, schedule: {total_steps: 1500, milestones: []}}
