# The WSVD curation (wsvd.smk): config checks, paths and input functions of the WSVD curation rules.
#   R/synth/wsvd/               synthetic stereo videos (wsvd.source: synthetic)
#   R/shards/wsvd/index.json    curated clips (raw-KITTI sample schema)
#   R/reports/curate_wsvd.json  every clip, kept or dropped and why (+ curate_wsvd.png contact sheet)

WSVD = config["wsvd"]
WSVD_SYNTH = os.path.join(SYNTH, "wsvd")
# optional keys of wsvd.synthetic (`mmsf synth-wsvd` defaults)
WSVD["synthetic"] = {"clean": 2, "calibration": "fixed", **WSVD["synthetic"]}

if WSVD["enabled"] and WSVD["source"] != "synthetic" and not WSVD["path"]:
    raise ValueError(f"wsvd.path: wsvd.source is {WSVD['source']!r}: set wsvd.path to the folder of "
                     "side-by-side videos (videos) or the frame-folder root ROOT/data/<id>/ (frames)")


def wsvd_targets():
    if not WSVD["enabled"]:
        return []
    return [shard_index("wsvd"), results("reports", "curate_wsvd.json")]


def get_wsvd_input(wildcards):
    inputs = {}
    if WSVD["source"] == "synthetic":
        inputs["source"] = os.path.join(WSVD_SYNTH, "expected.json")
    else:
        inputs["source"] = WSVD["path"]
    if WSVD["clips"]:
        inputs["clips"] = WSVD["clips"]
    if WSVD["config"]:
        inputs["config"] = repo_path(WSVD["config"])
    return inputs


def wsvd_source_flag(wildcards, input):
    if WSVD["source"] == "synthetic":
        return f"--videos {shlex.quote(os.path.join(os.path.dirname(input.source), 'videos'))}"
    return f"--{WSVD['source']} {shlex.quote(input.source)}"


def wsvd_option_flags(wildcards, input):
    flags = [f"--{name} {shlex.quote(input[name])}" for name in ("clips", "config") if name in input.keys()]
    return " ".join(flags)

