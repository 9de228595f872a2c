# The long self-supervised recipe on the embedded synthetic world (configs/pipeline_long.yaml), for a
# CPU that can be left running: the main recipe for 3000 instead of 600 steps, the paper's milestones
# scaled to the run, the disparity detached in the scene-flow loss for the whole run as in the main
# recipe. Loaded strictly by `mmsf train --config` (mmsf.training.config.ExperimentConfig).
base: synthetic_selfsup.yaml

schedule:                 # the paper's milestones at 150/400, 250/400, 300/400, 350/400 of the run
  total_steps: 3000
  milestones: [1125, 1875, 2250, 2625]

detach_steps: 3000        # the whole run, as in the main recipe (its comment says why)

run:
  ckpt_interval: 250
  val_interval: 750
  image_every: 250
  eval_every: 300         # the learning curve every 300 steps
