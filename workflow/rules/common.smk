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
from pathlib import Path

import yaml
from snakemake.utils import validate


# A --configfile is the whole config: Snakemake would merge it over the Snakefile's default
# (configs/pipeline.yaml), so that a section missing from the user's file silently came from the
# synthetic recipe. With --configfile the default is dropped (as `--replace-workflow-config` does) and the
# schema below names any missing section; --config KEY=VALUE still applies on top.
if workflow.overwrite_configfiles:
    import copy
    import sys

    config.clear()
    config.update(copy.deepcopy(workflow.config_settings.overwrite_config))
    print(f"mmsf: config from {', '.join(map(str, workflow.overwrite_configfiles))} alone"
          f"{' + --config' if workflow.config_settings.config else ''} (configs/pipeline.yaml not merged in)",
          file=sys.stderr)



class _UniqueKeyLoader(yaml.SafeLoader):
    """Snakemake's YAML reading keeps the last of two equal keys; a pipeline config must not have any."""

    def construct_mapping(self, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            line = key_node.start_mark.line + 1
            if isinstance(key, str) and seen.setdefault(key, line) != line:
                raise ValueError(f"{self.name}:{line}: duplicate key {key!r} (first on line {seen[key]})")
        return super().construct_mapping(node, deep=deep)


for _path in workflow.overwrite_configfiles or workflow.configfiles:
    with open(_path, encoding="utf-8") as _handle:
        _loader = _UniqueKeyLoader(_handle)
        _loader.name = str(_path)
        try:
            _loader.get_single_data()
        finally:
            _loader.dispose()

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


# ---- data ---------------------------------------------------------------------------------------


def get_manifest(wildcards):
    kind = wildcards.archive_set.split("/")[0]  # raw | kitti2015
    if SOURCE == "synthetic":
        return os.path.join(SYNTH, f"{kind}_manifest.tsv")
    return repo_path(config["data"]["kitti"][f"{kind}_manifest"])


def needed_raw_archives():
    """KITTI: only the train + val drives and their dates' calibration (the 29 excluded drives, about
    46 GB, are never read). Synthetic: None = every archive of the world's manifest."""
    if SOURCE == "synthetic":
        return None
    drives = []
    for name in ("train", "val"):
        with open(get_scene_list(name)) as fh:
            drives += [line.strip() for line in fh if line.strip()]
    dates = sorted({drive[:10] for drive in drives})
    return [f"{d}_calib.zip" for d in dates] + [f"{drive}.zip" for drive in drives]


def only_flag(wildcards):
    """A KITTI 2015 archive set is one archive of the manifest; the raw set is the needed drives."""
    kind, _, name = wildcards.archive_set.partition("/")
    if name:
        return f"--only {name}.zip"
    needed = needed_raw_archives()
    return "--only " + " ".join(needed) if needed else ""


def extract_manifest_flag(wildcards, input):
    """The raw set extracts exactly the manifest's archives; a KITTI 2015 set is its folder's one zip
    (the manifest lists all three)."""
    if wildcards.archive_set != "raw":
        return ""
    return f"--manifest {shlex.quote(input.manifest)} {only_flag(wildcards)}"


def get_base_url(wildcards):
    """`--base-url ...` for the download stage: the synthetic folder (file://), a local archive folder,
    or the configured mirror; empty when the manifest URLs are used as they are."""
    if SOURCE == "synthetic":
        url = f"{Path(SYNTH).absolute().as_uri()}/"
    elif config["data"]["kitti"]["local_archives"]:
        url = f"{Path(config['data']['kitti']['local_archives']).absolute().as_uri()}/"
    else:
        url = config["data"]["kitti"]["base_url"]
    return f"--base-url {shlex.quote(url)}" if url else ""


def get_scene_list(name):
    """One of the scene lists (train, val, excluded) for the split stage."""
    if SOURCE == "synthetic":
        return os.path.join(SYNTH, "scenes", f"{name}_scenes.txt")
    return repo_path(config["data"]["kitti"][f"{name}_scenes"])


def extract_report(archive_set):
    return data_path(archive_set, ".extracted", "extract_report.json")


def kitti2015_scenes():
    """Training scenes of the KITTI 2015 set: 200, or the synthetic world's count (ids above it are
    simply absent there, so `train` / `val` keep their meaning)."""
    return config["data"]["synthetic"]["kitti2015"] if SOURCE == "synthetic" else 200


def shard_index(name):
    return results("shards", name, "index.json")


def kitti2015_index(ids):
    return shard_index(f"kitti2015_{ids}")


# ---- models -------------------------------------------------------------------------------------


def launcher(wildcards, resources):
    """Several GPUs: torchrun inside the allocation (the SLURM plugin already wraps the job in srun)."""
    if resources.gpu > 1:
        return f"torchrun --standalone --nproc-per-node {resources.gpu} -m mmsf"
    return "python -m mmsf"


def max_steps_flag(wildcards):
    steps = config["train"]["max_steps"]
    return f"--max-steps {steps}" if steps else ""


def get_stage(wildcards):
    return config["finetune"]["stages"][FINETUNE_STAGES.index(wildcards.stage)]


def model_checkpoint(model):
    return results("models", model, "final.ckpt")


def get_finetune_input(wildcards):
    """Stage k starts from stage k-1, the first stage from the self-supervised model."""
    stage = get_stage(wildcards)
    position = FINETUNE_STAGES.index(wildcards.stage)
    init = model_checkpoint(f"finetune_{FINETUNE_STAGES[position - 1]}" if position else "selfsup")
    inputs = {
        "experiment": repo_path(stage["experiment"]),
        "init": init,
        "kitti": kitti2015_index(stage["train_ids"]),
        # Raw clips of all 32 drives (validation + train), as the released fine-tuning recipe.
        "raw": shard_index("all"),
    }
    if stage["val_ids"]:
        inputs["val"] = kitti2015_index(stage["val_ids"])
    return inputs


def optional_dir_flag(flag, name):
    """params helper: `<flag> <folder of input.name>`, or nothing when the rule has no such input."""

    def render(wildcards, input):
        return f"{flag} {shlex.quote(os.path.dirname(input[name]))}" if name in input.keys() else ""

    return render


def pictures_flag(wildcards, output):
    if not config["evaluate"]["pictures"]:
        return ""
    # The pictures folder is an output for the report only (no rule reads it).
    return f"--pictures {shlex.quote(output.pictures)} --num-pictures {config['evaluate'].get('num_pictures', 4)}"


def evaluate_picture_outputs():
    """The evaluate rule's pictures folder (a report item), when pictures are on."""
    if not config["evaluate"]["pictures"]:
        return {}
    return {"pictures": report(
        directory(results("eval", "{model}", "{ids}", "pictures")), patterns=["{key}.png"],
        caption="../report/pictures.rst", category="3. Pictures", subcategory="{model} on {ids}",
        labels={"model": "{model}", "ids": "{ids}", "image": "{key}"})}


def learning_curve_outputs():
    """The self-supervised run's learning_curve.png (a report item), when its experiment draws one."""
    with open(repo_path(config["train"]["experiment"])) as handle:
        run = (yaml.safe_load(handle) or {}).get("run") or {}
    if not run.get("eval_every"):
        return {}
    return {"curve": report(results("models", "selfsup", "learning_curve.png"),
                            caption="../report/learning_curve.rst", category="2. Learning curve",
                            labels={"model": "selfsup"})}


def learning_curve_input(wildcards):
    """The held-out KITTI 2015-style ids for the self-supervised run's learning curve, when its experiment
    asks for one (run.eval_every > 0; see mmsf.training.learning_curve)."""
    return {"eval": kitti2015_index(config["evaluate"]["finetune_ids"])} if learning_curve_outputs() else {}


def get_baseline_input(wildcards):
    inputs = {"experiment": repo_path(config["train"]["experiment"])}
    if wildcards.baseline == "constant":
        # Median GT disparity of the fine-tuning ids, disjoint from the held-out val ids.
        inputs["kitti"] = kitti2015_index("train")
    return inputs


def experiment_model(path):
    """Preset and evaluation resolution of an experiment YAML (model.preset, val_data.height/width)."""
    with open(path) as handle:
        experiment = yaml.safe_load(handle)
    try:
        return {"preset": experiment["model"]["preset"], "height": experiment["val_data"]["height"],
                "width": experiment["val_data"]["width"]}
    except (KeyError, TypeError) as error:
        raise ValueError(f"{path}: no model.preset / val_data.height / val_data.width ({error})") from None


def final_model():
    return f"finetune_{FINETUNE_STAGES[-1]}" if FINETUNE_STAGES else "selfsup"


def all_targets():
    ev = config["evaluate"]
    targets = [
        results("reports", "validate_raw.json"),
        results("eval", "selfsup", ev["selfsup_ids"], "metrics.json"),
    ]
    if FINETUNE_STAGES:
        targets.append(results("eval", final_model(), ev["finetune_ids"], "metrics.json"))
    if ev["baselines"]:
        # on the self-supervised model's ids and on the fine-tuned model's, so each has its reference
        targets += [results("eval", f"baseline_{b}", ids, "metrics.json")
                    for b in ("untrained", "constant")
                    for ids in dict.fromkeys((ev["selfsup_ids"], ev["finetune_ids"]))]
    if ev["export"]:
        targets.append(results("export", final_model(), ev["finetune_ids"], "export.json"))
    return targets


def data_targets():
    return [
        results("reports", "validate_raw.json"),
        shard_index("train"),
        shard_index("val"),
        *[kitti2015_index(ids) for ids in ("all", "train", "val")],
    ]
