# Training in the wild (supplementary "Self-Supervised Learning in the Wild"): train on the curated
# stereo videos (R/shards/wsvd) from the self-supervised model, with the normalised disparity and the
# per-pair disparity scale fit (experiment wild.experiment, model "wild"), next to the same run with the
# shards' assumed 0.54 m / f = 700 px camera (wild.reference_experiment, model "wild_assumed"); evaluate
# both and the self-supervised model ("before") on stereo videos of unknown calibration with ground
# truth (R/eval/wild/metrics.json: scale-invariant depth and Fl).
#   R/synth/wsvd_test/        held-out synthetic test videos (random camera each) + gt/<id>.npz
#   R/models/wild{,_assumed}/  the two runs (--init from models/selfsup/final.ckpt)

WILD = config["wild"]
WILD_TEST = os.path.join(SYNTH, "wsvd_test")

if WILD["enabled"] and not WSVD["enabled"]:
    raise ValueError("wild.enabled needs the curated stereo videos: set wsvd.enabled (or disable wild)")
if WILD["enabled"] and WILD["test"]["source"] == "folder" and not WILD["test"]["path"]:
    raise ValueError("wild.test.path: wild.test.source is 'folder': set it to a folder holding videos/<id>.mp4 "
                     "and gt/<id>.npz (or set wild.test.source to none)")

WILD_EXPERIMENTS = {"wild": WILD["experiment"]}
if WILD["reference_experiment"]:
    WILD_EXPERIMENTS["wild_assumed"] = WILD["reference_experiment"]


wildcard_constraints:
    wild_model="|".join(WILD_EXPERIMENTS),


def wild_targets():
    if not WILD["enabled"]:
        return []
    if WILD["test"]["source"] == "none":
        return [model_checkpoint(name) for name in WILD_EXPERIMENTS]
    return [results("eval", "wild", "metrics.json")]


def wild_test_dirs(wildcards):
    """(videos, gt) folders of the test videos (evaluate_wild runs only when wild.test.source is not none)."""
    root = WILD_TEST if WILD["test"]["source"] == "synthetic" else WILD["test"]["path"]
    return os.path.join(root, "videos"), os.path.join(root, "gt")


def get_wild_eval_input(wildcards):
    inputs = {name: model_checkpoint(name) for name in WILD_EXPERIMENTS}
    inputs["before"] = model_checkpoint("selfsup")
    inputs["experiment"] = repo_path(WILD["experiment"])
    if WILD["test"]["source"] == "synthetic":
        inputs["test"] = os.path.join(WILD_TEST, "expected.json")
    return inputs


def wild_checkpoint_flags(wildcards, input):
    names = [*WILD_EXPERIMENTS, "before"]
    flags = [f"--checkpoint {name}={shlex.quote(input[name])}" for name in names]
    # the self-supervised model was trained on a calibrated KITTI-like camera: it gets the camera
    # `mmsf infer` assumes for it without intrinsics; the wild runs the curated videos' 700 px convention
    return " ".join([*flags, "--infer-camera before"])


rule synth_wsvd_test:
    output:
        expected=os.path.join(WILD_TEST, "expected.json"),
    params:
        out=dir_of("expected"),
        world=WSVD["synthetic"],
        test=WILD["test"]["synthetic"],
    log:
        log_file("synth_wsvd_test.log"),
    conda:
        MMSF_ENV
    threads: 1
    shell:
        "python -m mmsf synth-wsvd --out {params.out:q} --seed {params.test[seed]} --defects clean"
        " --clean {params.test[videos]} --calibration random --ground-truth"
        " --frames {params.world[frames]} --height {params.world[height]} --width {params.world[width]}"
        " --layout videos --no-progress > {log:q} 2>&1"


rule train_wild:
    input:
        experiment=lambda wildcards: repo_path(WILD_EXPERIMENTS[wildcards.wild_model]),
        init=model_checkpoint("selfsup"),
        shards=shard_index("wsvd"),
    output:
        checkpoint=model_checkpoint("{wild_model}"),
    params:
        launch=launcher,
        max_steps=max_steps_flag,
        out=dir_of("checkpoint"),
        shards=dir_of("shards"),
    log:
        log_file("train_{wild_model}.log"),
    conda:
        MMSF_ENV
    threads: config["train"]["threads"]
    resources:
        gpu=config["train"]["gpus"],
    shell:
        "{params.launch} train --config {input.experiment:q} --init {input.init:q} --out {params.out:q}"
        " --threads {threads} --train-shards {params.shards:q} --resume --on-config-change restart"
        " {params.max_steps} > {log:q} 2>&1"


rule evaluate_wild:
    input:
        unpack(get_wild_eval_input),
    output:
        metrics=results("eval", "wild", "metrics.json"),
    params:
        checkpoints=wild_checkpoint_flags,
        dirs=wild_test_dirs,
        # every model at the in-the-wild recipe's input resolution
        model=lambda wildcards, input: experiment_model(input.experiment),
    log:
        log_file("evaluate", "wild.log"),
    conda:
        MMSF_ENV
    threads: config["evaluate"]["threads"]
    shell:
        "python -m mmsf evaluate-wild {params.checkpoints} --videos {params.dirs[0]:q} --gt {params.dirs[1]:q}"
        " --height {params.model[height]} --width {params.model[width]} --threads {threads}"
        " --out {output.metrics:q} > {log:q} 2>&1"
