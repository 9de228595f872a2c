# SLURM profile (snakemake-executor-plugin-slurm; pip install snakemake-executor-plugin-slurm).
#   snakemake --profile workflow/profiles/slurm --configfile configs/pipeline_kitti.yaml \
#       --config data_dir=/scratch/$USER/kitti \
#       --set-resources 'train:slurm_partition="gpu"' 'finetune:slurm_partition="gpu"'
# Keys mirror snakemake's command-line flags. Partition and account are site settings: the
# defaults below are empty strings, meaning "let sbatch pick the user's default"; set them for your
# cluster with --default-resources slurm_partition=... slurm_account=... or --set-resources per rule
# (or copy this profile and edit it).
executor: slurm
jobs: 50
latency-wait: 60
rerun-incomplete: true
keep-going: true
printshellcmds: true
show-failed-logs: true
# Cluster hiccups (node failure, preemption): resubmit; train/finetune resume from checkpoints/.
retries: 2
default-resources:
  slurm_partition: ""
  slurm_account: ""
  mem_mb: 8000
  runtime: 120
set-resources:
  download:
    runtime: 1440
  shard:
    mem_mb: 16000
    runtime: 720
  train:
    gpu: 1
    cpus_per_gpu: 16
    mem_mb: 64000
    runtime: 4320
  finetune:
    gpu: 1
    cpus_per_gpu: 16
    mem_mb: 64000
    runtime: 4320
  evaluate:
    gpu: 1
    cpus_per_gpu: 4
    mem_mb: 16000
    runtime: 120
set-threads:
  train: 16
  finetune: 16
