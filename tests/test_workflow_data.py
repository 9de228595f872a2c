"""The data stages for real on a tiny synthetic world: synth -> download (file://) -> extract ->
split -> validate -> shard, then a forced rerun of one stage that must leave the rest alone."""

from __future__ import annotations

import json
import time

import pytest
from workflow_helpers import PIPELINE_TEST, job_counts, snakemake

pytestmark = pytest.mark.slow

RUN = "results/test"
SHARDS = [f"{RUN}/shards/train/index.json", f"{RUN}/shards/val/index.json"]
KITTI2015_EXTRACTED = [f"{RUN}/data/kitti2015/{name}/.extracted/extract_report.json"
                       for name in ("data_scene_flow", "data_scene_flow_multiview", "data_scene_flow_calib")]
UPSTREAM = [
    f"{RUN}/synth/raw_manifest.tsv",
    f"{RUN}/data/archives/raw/download_report.json",
    f"{RUN}/data/raw/.extracted/extract_report.json",
    f"{RUN}/split.json",
    f"{RUN}/reports/validate_raw.json",
]


def run(workdir, *targets, extra=()):
    started = time.monotonic()
    # Targets first: --forcerun takes any number of values and would swallow them.
    result = snakemake("--cores", "2", *targets, *extra, workdir=workdir,
                       configfile=PIPELINE_TEST)
    assert result.returncode == 0, result.stdout + result.stderr
    return result, time.monotonic() - started


def test_data_stages_run_and_a_forced_stage_reruns_alone(tmp_path):
    first, seconds = run(tmp_path, *SHARDS, *KITTI2015_EXTRACTED)
    print(f"data stages: {seconds:.1f} s")
    assert job_counts(first) == {"synth": 1, "download": 4, "extract": 4, "split": 1, "validate": 1,
                                        "shard": 2}
    for target in (*SHARDS, *UPSTREAM, *KITTI2015_EXTRACTED):
        assert (tmp_path / target).is_file(), target
    # Every job wrote its log; the stage CLIs name what they did there.
    log_dir = tmp_path / RUN / "logs"
    logs = {p.relative_to(log_dir).as_posix() for p in log_dir.rglob("*.log")}
    expected_logs = {"synth.log", "download/raw.log", "extract/kitti2015/data_scene_flow.log",
                     "shard/train.log"}
    assert expected_logs <= logs, logs
    assert "synth: 3 drives" in (log_dir / "synth.log").read_text()
    assert json.loads((tmp_path / RUN / "reports" / "validate_raw.json").read_text())
    for index in SHARDS:
        shard_dir = (tmp_path / index).parent
        tars = json.loads((tmp_path / index).read_text())["shards"]
        assert tars and all((shard_dir / t["name"]).is_file() for t in tars)
    # KITTI 2015 archives land side by side, each under its own folder.
    assert (tmp_path / RUN / "data" / "kitti2015" / "data_scene_flow_multiview" / "training").is_dir()

    again, _ = run(tmp_path, *SHARDS, *KITTI2015_EXTRACTED)
    assert "Nothing to be done" in again.stdout + again.stderr

    before = {p: (tmp_path / p).stat().st_mtime_ns for p in (*UPSTREAM, *SHARDS)}
    tar_bytes = {p: (tmp_path / p).read_bytes() for p in SHARDS}
    forced, _ = run(tmp_path, *SHARDS, extra=("--forcerun", "shard"))
    assert job_counts(forced) == {"shard": 2}
    after = {p: (tmp_path / p).stat().st_mtime_ns for p in before}
    assert all(after[p] == before[p] for p in UPSTREAM), "an upstream stage was redone"
    assert all(after[p] > before[p] for p in SHARDS), "the forced stage did not rerun"
    # Deterministic stage: the rerun writes the same index (and with it the same tar hashes).
    assert all((tmp_path / p).read_bytes() == tar_bytes[p] for p in SHARDS)
