# Config validation, path helpers and input functions shared by every rule file.
#
# Layout (R = <results_dir>/<run_name>, D = data_dir or R/data):
#   R/synth/                      synthetic world (source: synthetic)
#   D/archives/raw/, D/archives/kitti2015/<archive>/   verified zips + download_report.json
#   D/raw/, D/kitti2015/<archive>/  extracted trees + .extracted/extract_report.json
#   R/split.json, R/reports/      split manifest, validation report
#   R/shards/{train,val}/         raw clips;  R/shards/kitti2015_{all,train,val}/  KITTI 2015 sets
#   R/models/{selfsup,finetune_<stage>}/   final.ckpt (+ checkpoints/ kept for resume)
#   R/models/baseline_{untrained,constant}/final.ckpt
#   R/eval/<model>/<ids>/metrics.json (+ pictures/), R/export/<model>/<ids>/export.json
#   R/logs/                       one log per job

import os
import shlex
import sys
from pathlib import Path

from snakemake.utils import validate

# workflow/lib/ is plain Python; Snakemake puts the Snakefile's folder (the repository) on sys.path.
from workflow.lib.pipeline_config import pipeline_config, read_experiment

# `base: <file>` (a pipeline config of the repository, e.g. configs/pipeline_long.yaml's
# configs/pipeline.yaml) resolved underneath the config; the schema never sees the key.
_resolved, _bases, _note = pipeline_config(
    config, workflow.configfiles, workflow.basedir, command_line=bool(COMMAND_LINE_CONFIGFILES))
config.clear()
config.update(_resolved)
if _note:
    print(_note, file=sys.stderr)

validate(config, schema="../schemas/pipeline.schema.yaml")

SOURCE = config["data"]["source"]
RESULTS = os.path.join(config["results_dir"], config["run_name"])
DATA = config["data_dir"] or os.path.join(RESULTS, "data")
SYNTH = os.path.join(RESULTS, "synth")
# The KITTI 2015 archives, each extracted into <data_dir>/kitti2015/<name>/ (see download.smk).
KITTI2015_ARCHIVES = ("data_scene_flow", "data_scene_flow_multiview", "data_scene_flow_calib")
FINETUNE_STAGES = [stage["name"] for stage in config["finetune"]["stages"]]

# Every rule runs `python -m mmsf` from this checkout (installed editable or not, in the current
# environment or the rule's conda env); Snakemake's default prefix is kept. Braces are doubled
# because Snakemake formats the prefix like a shell command.
_REPO = shlex.quote(workflow.basedir)
shell.prefix(f"set -euo pipefail; export PYTHONPATH={_REPO}${{{{PYTHONPATH:+:$PYTHONPATH}}}}; ")
MMSF_ENV = "../envs/mmsf.yaml"

if len(set(FINETUNE_STAGES)) != len(FINETUNE_STAGES):
    raise ValueError(f"finetune.stages: stage names must be unique, got {FINETUNE_STAGES}")


def check_recipes_fit_the_source():
    """The shipped recipes are named for their world (configs/experiments/{synthetic,kitti}_*.yaml): one of
    the other world is an error (e.g. KITTI data trained with the 600-step synthetic recipe). Experiments
    of other names are the user's own and are not second-guessed."""
    other = {"kitti": "synthetic_", "synthetic": "kitti_"}[SOURCE]
    used = [("train.experiment", config["train"]["experiment"])]
    used += [(f"finetune.stages[{i}].experiment", stage["experiment"])
             for i, stage in enumerate(config["finetune"]["stages"])]
    wrong = [f"{key}: {path}" for key, path in used if os.path.basename(path).startswith(other)]
    if wrong:
        raise ValueError(f"data.source is {SOURCE}, but these experiments are recipes for the "
                         f"{other.rstrip('_')} world: {'; '.join(wrong)} (use configs/experiments/"
                         f"{SOURCE}_*.yaml or an experiment of your own)")


check_recipes_fit_the_source()


wildcard_constraints:
    archive_set="raw|kitti2015/(" + "|".join(KITTI2015_ARCHIVES) + ")",
    subset="train|val|all",
    ids="all|train|val",
    stage="[A-Za-z0-9]+",
    baseline="untrained|constant",
    model="selfsup|finetune_[A-Za-z0-9]+|baseline_(untrained|constant)",


def results(*parts):
    return os.path.join(RESULTS, *parts)


def data_path(*parts):
    return os.path.join(DATA, *parts)


def log_file(*parts):
    return os.path.join(RESULTS, "logs", *parts)


def repo_path(path):
    """Repository files (experiments, manifests, scene lists) resolve against the repository, so the
    workflow runs from any working directory (--directory)."""
    return path if os.path.isabs(path) else os.path.join(workflow.basedir, path)


def experiment_bases(path):
    """The files an experiment YAML states as its base (and theirs): inputs of the rules that train
    with it, so that editing a base reruns them as editing the experiment does."""
    return [str(base) for base in read_experiment(repo_path(path))[1]]


def dir_of(name, levels=1):
    """params helper: the folder of a named input/output file (stage CLIs take folders, rules declare
    the done file inside them); levels=2 for ROOT/.extracted/extract_report.json -> ROOT. For a
    named list of files, the first one's."""

    def folder(wildcards, input, output):
        path = {**dict(input.items()), **dict(output.items())}[name]
        path = path if isinstance(path, str) else path[0]
        for _ in range(levels):
            path = os.path.dirname(path)
        return path

    return folder

