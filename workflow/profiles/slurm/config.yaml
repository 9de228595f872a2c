# SLURM profile (pip install -e ".[slurm]": snakemake-executor-plugin-slurm):
#
#   export MMSF_SLURM_ACCOUNT=myproject MMSF_SLURM_PARTITION=cpu MMSF_SLURM_GPU_PARTITION=gpu
#   snakemake --profile workflow/profiles/slurm \
#       --configfile configs/pipeline_kitti.yaml --config data_dir=/scratch/$USER/kitti
#
# Keys mirror snakemake's command-line flags. Account and partitions are site settings, read from the
# environment variables above, which must be set: MMSF_SLURM_ACCOUNT=none submits without an account
# (clusters without accounts), MMSF_SLURM_PARTITION=default uses the cluster's default partition;
# MMSF_SLURM_GPU_PARTITION (train, finetune and the evaluation group) defaults to MMSF_SLURM_PARTITION.
# A partition sinfo does not list is refused before anything runs; an account is checked by the
# plugin (sacctmgr / sshare) at the first submission.
#
# What each job requests (threads -> --cpus-per-task, mem_mb -> --mem, runtime -> -t, gpu -> --gpus) is
# declared by its rule in workflow/rules/*.smk, from the pipeline config's threads / gpus; override one
# with --set-resources RULE:NAME=VALUE (a command-line list replaces this profile's whole list, so
# repeat the entries below you still want). A train, finetune, shard, evaluate or export job killed for
# memory is retried with twice the memory.
#
# Small jobs run together: the data stages (fetch: synth, download, extract; shards: split, validate,
# shard, shard_kitti2015) and the evaluation (make_baseline, evaluate, export) are each one SLURM job.
# Their members run in parallel inside it; pass --cores N (N = CPUs of a node) to cap one group job at
# N CPUs: members beyond that run one after the other (N also caps the CPUs of all jobs in flight).
#
# Clusters without an accounting database (sacct says "Slurm accounting storage is disabled"): add
# --slurm-status-command squeue (job states then come from squeue; the cluster's MinJobAge must keep
# finished jobs for a few minutes). Compute nodes without internet: run `snakemake data` (downloads) on a
# login node first.
__use_yte__: true
__definitions__:
  - import os
  - |
    def site(name, example):
        value = os.environ.get(name, "").strip()
        if not value:
            raise ValueError(
                f"workflow/profiles/slurm: the environment variable {name} is not set; "
                f"export {name}={example}")
        return value
  - account = site("MMSF_SLURM_ACCOUNT", "<your SLURM account> (or none for no account)")
  - partition = site("MMSF_SLURM_PARTITION", "<partition> (or default for the cluster's default)")
  - partition = "" if partition == "default" else partition
  - gpu_partition = os.environ.get("MMSF_SLURM_GPU_PARTITION", "").strip() or partition
  - gpu_partition = "" if gpu_partition == "default" else gpu_partition
  - import shutil, subprocess, sys
  # A dry run (-n) needs no cluster; a real one submits with sbatch (the plugin hangs without it).
  - dry_run = any(a in ("--dry-run", "--dryrun") or (a[:1] == "-" and a[1:2] != "-" and "n" in a) for a in sys.argv[1:])
  - |
    if not dry_run and shutil.which("sbatch") is None:
        raise ValueError(
            "workflow/profiles/slurm: sbatch is not on PATH; this profile submits every job with sbatch: "
            "run snakemake where SLURM's commands are (a login node, or after loading the site's slurm "
            "module), or use workflow/profiles/local on one machine")
  # Partitions are checked against sinfo when the controller answers (a missing one would otherwise
  # only show up as a failed submission, whose sbatch message Snakemake drops for group jobs).
  - |
    def partitions():
        if shutil.which("sinfo") is None:
            return None
        listed = subprocess.run(["sinfo", "--noheader", "--format=%R"], capture_output=True, text=True)
        return set(listed.stdout.split()) if listed.returncode == 0 else None
  - known = partitions()
  - |
    for name, value in (("MMSF_SLURM_PARTITION", partition), ("MMSF_SLURM_GPU_PARTITION", gpu_partition)):
        if known is not None and value and value not in known:
            raise ValueError(
                f"workflow/profiles/slurm: {name}={value}: no such partition on this cluster "
                f"(sinfo lists: {', '.join(sorted(known))})")

executor: slurm
jobs: 50
latency-wait: 60
rerun-incomplete: true
keep-going: true
printshellcmds: true
show-failed-logs: true
# Node failures, preemption, scancel, memory kills: resubmit; train / finetune resume from their
# checkpoints/ folder.
retries: 2
# Keep the SLURM log of every job (.snakemake/slurm_logs/), not only of the failed ones.
slurm-keep-successful-logs: true
default-resources:
  slurm_partition: ?partition
  slurm_account: ?"" if account == "none" else account
  mem_mb: 4000
  runtime: 120
set-resources:
  train:
    slurm_partition: ?gpu_partition
  finetune:
    slurm_partition: ?gpu_partition
  evaluate:
    slurm_partition: ?gpu_partition
  export:
    slurm_partition: ?gpu_partition
  # in the evaluate group (one SLURM job, one partition) with evaluate and export
  make_baseline:
    slurm_partition: ?gpu_partition
group-components:
  - fetch=8
  - shards=8
  - evaluate=8
