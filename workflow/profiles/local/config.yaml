# Local profile: one machine.  snakemake --profile workflow/profiles/local
# Keys mirror snakemake's command-line flags.
cores: all
# Jobs whose outputs are incomplete (killed machine) are rerun; train/finetune resume from
# their checkpoints/ folder, so nothing already trained is lost.
rerun-incomplete: true
keep-going: true
printshellcmds: true
show-failed-logs: true
# GPUs: train / finetune claim `gpu` = train.gpus of the pipeline config; add `--resources gpu=N`
# (N = the machine's GPUs) so that concurrent jobs never claim more GPUs than there are.
