# Models and their evaluation (common.smk has the layout): training inputs, flags and targets.


def launcher(wildcards, resources):
    """Several ranks (one per GPU, or the `ranks` resource on CPU): torchrun inside the allocation (the
    SLURM plugin already wraps the job in srun)."""
    ranks = getattr(resources, "ranks", resources.gpu)
    if ranks > 1:
        return f"torchrun --standalone --nproc-per-node {ranks} -m mmsf"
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
        "experiment_bases": experiment_bases(stage["experiment"]),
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
    run = read_experiment(repo_path(config["train"]["experiment"]))[0].get("run") or {}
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
    inputs = {"experiment": repo_path(config["train"]["experiment"]),
              "experiment_bases": experiment_bases(config["train"]["experiment"])}
    if wildcards.baseline == "constant":
        # Median GT disparity of the fine-tuning ids, disjoint from the held-out val ids.
        inputs["kitti"] = kitti2015_index("train")
    return inputs


def experiment_model(path):
    """Preset and evaluation resolution of an experiment YAML (model.preset, val_data.height/width)."""
    experiment = read_experiment(path)[0]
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

