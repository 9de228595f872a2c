# Data stages (common.smk has the layout): manifests, archive sets, scene lists and shard sets.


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


def data_targets():
    return [
        results("reports", "validate_raw.json"),
        shard_index("train"),
        shard_index("val"),
        *[kitti2015_index(ids) for ids in ("all", "train", "val")],
    ]

