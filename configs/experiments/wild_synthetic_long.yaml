# The long pipeline's training in the wild (configs/pipeline_long.yaml): wild_synthetic.yaml for 96
# instead of 24 steps (8 passes over its dozen curated clips), the milestone scaled. A normalised
# disparity forces every decoding level's logit to one fixed statistic, which the initialising model's
# intermediate levels are far from; the network needs steps to adapt, and too many let the flow diverge
# on held-out videos (docs/results.md). `wild_synthetic_long_assumed.yaml` is its assumed-camera
# reference.
base: wild_synthetic.yaml

schedule:
  total_steps: 96
  milestones: [72]

detach_steps: 96          # the whole run, as the synthetic self-supervised recipe (docs/results.md)

run:
  log_interval: 20
  ckpt_interval: 60
