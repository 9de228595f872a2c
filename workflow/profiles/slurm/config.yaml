# SLURM profile (pip install snakemake-executor-plugin-slurm):
#
#   export MMSF_SLURM_ACCOUNT=myproject MMSF_SLURM_PARTITION=cpu MMSF_SLURM_GPU_PARTITION=gpu
#   snakemake --profile workflow/profiles/slurm \
#       --configfile configs/pipeline_kitti.yaml --config data_dir=/scratch/$USER/kitti
#
# Keys mirror snakemake's command-line flags. Account and partitions are site settings, read from
# the environment variables above; unset = empty = the plugin's choice (it guesses the account and
# uses the cluster's default partition). Setting them with --default-resources / --set-resources
# on the command line also works, but a command-line list REPLACES this profile's whole list, so
# repeat the gpu / mem_mb / runtime entries you still want (or copy this profile and edit it).
# Compute nodes without internet: run `snakemake data` (downloads) on a login node first.
__use_yte__: true
__definitions__:
  - import os
  - partition = os.environ.get("MMSF_SLURM_PARTITION", "")
  - gpu_partition = os.environ.get("MMSF_SLURM_GPU_PARTITION", partition)

executor: slurm
jobs: 50
latency-wait: 60
rerun-incomplete: true
keep-going: true
printshellcmds: true
show-failed-logs: true
# Node failures and preemption: resubmit; train / finetune resume from their checkpoints/ folder.
retries: 2
default-resources:
  slurm_partition: ?partition
  slurm_account: ?os.environ.get("MMSF_SLURM_ACCOUNT", "")
  mem_mb: 8000
  runtime: 120
set-resources:
  download:
    runtime: 1440
  extract:
    runtime: 720
  shard:
    mem_mb: 16000
    runtime: 720
  shard_kitti2015:
    runtime: 240
  train:
    slurm_partition: ?gpu_partition
    gpu: 1
    cpus_per_gpu: 16
    mem_mb: 64000
    runtime: 4320
  finetune:
    slurm_partition: ?gpu_partition
    gpu: 1
    cpus_per_gpu: 16
    mem_mb: 64000
    runtime: 4320
  evaluate:
    slurm_partition: ?gpu_partition
    gpu: 1
    cpus_per_gpu: 4
    mem_mb: 16000
    runtime: 240
  export:
    slurm_partition: ?gpu_partition
    gpu: 1
    cpus_per_gpu: 4
    mem_mb: 16000
    runtime: 240
set-threads:
  shard: 4
  train: 16
  finetune: 16
