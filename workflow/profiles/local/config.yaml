# Local profile: one machine.  snakemake --profile workflow/profiles/local
# Keys mirror snakemake's command-line flags.
cores: all
# Jobs whose outputs are incomplete (killed machine) are rerun; train/finetune resume from
# their checkpoints/ folder, so nothing already trained is lost.
rerun-incomplete: true
keep-going: true
printshellcmds: true
show-failed-logs: true
# Local GPUs: `--resources gpu=N` caps how many GPUs concurrent jobs may claim together.
resources:
  gpu: 1
