# Training in the wild (wild.smk): config checks, paths and input functions of its rules.
#   R/synth/wsvd_test/         held-out synthetic test videos (random camera each) + gt/<id>.npz
#   R/models/wild{,_assumed}/  the in-the-wild run and its assumed-camera reference
#   R/eval/wild/metrics.json   scale-invariant depth and Fl of both and of the self-supervised model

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

# wild.seeds training runs of each model: run k (seed offset k - 1, `mmsf train --seed-offset`) in
# R/models/<model> (k = 1) or R/models/<model>_seed<k>; evaluated as <model>@<k> when there are several,
# so that metrics.json's "summary" holds each model's mean and range over its runs.
WILD_RUNS = {}  # run folder name -> (model, experiment, seed offset)
for _model, _experiment in WILD_EXPERIMENTS.items():
    for _k in range(1, WILD["seeds"] + 1):
        WILD_RUNS[_model if _k == 1 else f"{_model}_seed{_k}"] = (_model, _experiment, _k - 1)


def wild_eval_name(run):
    model, _, offset = WILD_RUNS[run]
    return model if WILD["seeds"] == 1 else f"{model}@{offset + 1}"


def wild_targets():
    if not WILD["enabled"]:
        return []
    if WILD["test"]["source"] == "none":
        return [model_checkpoint(name) for name in WILD_RUNS]
    return [results("eval", "wild", "metrics.json")]


def wild_test_dirs(wildcards):
    """(videos, gt) folders of the test videos (evaluate_wild runs only when wild.test.source is not none)."""
    root = WILD_TEST if WILD["test"]["source"] == "synthetic" else WILD["test"]["path"]
    return os.path.join(root, "videos"), os.path.join(root, "gt")


def get_wild_eval_input(wildcards):
    inputs = {name: model_checkpoint(name) for name in WILD_RUNS}
    inputs["before"] = model_checkpoint("selfsup")
    inputs["experiment"] = repo_path(WILD["experiment"])
    inputs["experiment_bases"] = experiment_bases(WILD["experiment"])
    if WILD["test"]["source"] == "synthetic":
        inputs["test"] = os.path.join(WILD_TEST, "expected.json")
    return inputs


def wild_checkpoint_flags(wildcards, input):
    flags = [f"--checkpoint {wild_eval_name(run)}={shlex.quote(input[run])}" for run in WILD_RUNS]
    flags.append(f"--checkpoint before={shlex.quote(input['before'])}")
    # the self-supervised model was trained on a calibrated KITTI-like camera: it gets the camera
    # `mmsf infer` assumes for it without intrinsics; the wild runs the curated videos' 700 px convention
    return " ".join([*flags, "--infer-camera before"])
