# mmsf pipeline configuration: the long run on the embedded synthetic world, for a 2-core CPU that can be
# left running (`bash scripts/pipeline.sh --configfile configs/pipeline_long.yaml`): the default run
# (configs/pipeline.yaml, every setting not named here) with 14 instead of 10 raw drives, 3000 instead of
# 600 self-supervised steps (configs/experiments/synthetic_selfsup_long.yaml), and 96 instead of 24 steps
# of training in the wild (configs/experiments/wild_synthetic_long*.yaml).
# `base:` is a repository path, as every path of the pipeline config; the schema checks the merged result.
base: configs/pipeline.yaml

# Results land in <results_dir>/<run_name>/.
run_name: synthetic_long

data:
  synthetic:
    # Number of raw drives (split into train / val / excluded scene lists by `mmsf synth`).
    drives: 14

train:
  experiment: configs/experiments/synthetic_selfsup_long.yaml

wild:
  experiment: configs/experiments/wild_synthetic_long.yaml
  reference_experiment: configs/experiments/wild_synthetic_long_assumed.yaml
