# mmsf: data preparation, self-supervised training, fine-tuning and evaluation of Multi-Mono-SF.
#
#   snakemake --cores 4                                   # the synthetic world, end to end
#   snakemake --cores 4 data                              # data stages only (shards + validation)
#   snakemake --cores 4 curate_wsvd                       # the stereo web videos only: curated WSVD-style shards
#   snakemake --report report.html                        # after a run: one HTML page of the results
#   snakemake --profile workflow/profiles/slurm \
#       --configfile configs/pipeline_kitti.yaml --config data_dir=/big/disk/kitti
#
# Every stage is one `python -m mmsf <stage>` call; see workflow/rules/*.smk.

from snakemake.utils import min_version

min_version("9.0")


# configs/pipeline.yaml is the config unless --configfile names others: those are then the whole config
# (Snakemake would merge them over this default, so that a section missing from the user's file silently
# came from the synthetic recipe; the schema names it instead). --config KEY=VALUE applies on top either
# way. Snakemake lists the --configfile files in workflow.configfiles before any `configfile:` is read.
COMMAND_LINE_CONFIGFILES = list(workflow.configfiles)
if not COMMAND_LINE_CONFIGFILES:

    configfile: "configs/pipeline.yaml"


# `snakemake --report report.html` (after a run): metrics tables, learning curve, pictures and the WSVD
# contact sheet, with the captions of workflow/report/.
report: "workflow/report/workflow.rst"


include: "workflow/rules/common.smk"
include: "workflow/rules/data_common.smk"
include: "workflow/rules/models_common.smk"
include: "workflow/rules/synth.smk"
include: "workflow/rules/download.smk"
include: "workflow/rules/validate.smk"
include: "workflow/rules/split.smk"
include: "workflow/rules/shard.smk"
include: "workflow/rules/wsvd_common.smk"
include: "workflow/rules/wsvd.smk"
include: "workflow/rules/wild_common.smk"
include: "workflow/rules/wild.smk"
include: "workflow/rules/train_common.smk"
include: "workflow/rules/train.smk"
include: "workflow/rules/evaluate.smk"


localrules:
    all,
    data,


rule all:
    default_target: True
    input:
        all_targets(),
        wsvd_targets(),
        wild_targets(),


rule data:
    input:
        data_targets(),
        wsvd_targets(),
