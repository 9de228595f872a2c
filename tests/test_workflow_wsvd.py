"""The WSVD curation in the workflow: synth_wsvd -> curate_wsvd for real on a tiny synthetic set, and the
dry run of a user folder of videos (KITTI config)."""

from __future__ import annotations

import json

import pytest
from workflow_helpers import PIPELINE_TEST, job_counts, snakemake, write_config

WSVD_TEST = {"enabled": True, "source": "synthetic", "path": None, "clips": None,
             "config": "configs/curation/wsvd_synthetic.yaml", "shards": 1, "seed": 0,
             "synthetic": {"seed": 0, "frames": 20, "height": 64, "width": 96}}


def _commands(result) -> list[str]:
    lines = result.stdout.splitlines()
    return [line.split("Shell command: ", 1)[1] for line in lines if "Shell command: " in line]


@pytest.mark.slow
def test_wsvd_rules_run_for_real(tmp_path):
    config = write_config(tmp_path / "wsvd.yaml", PIPELINE_TEST, wsvd=WSVD_TEST)
    result = snakemake("--cores", "1", "curate_wsvd", workdir=tmp_path, configfile=config)
    assert result.returncode == 0, result.stdout + result.stderr
    assert job_counts(result) == {"synth_wsvd": 1, "curate_wsvd": 1}
    run = tmp_path / "results" / "test"
    report = json.loads((run / "reports" / "curate_wsvd.json").read_text())
    assert report["num_clips"] == 11 and report["kept_clips"] == 3  # 2 clean + the letterboxed one
    assert (run / "reports" / "curate_wsvd.png").is_file()
    index = json.loads((run / "shards" / "wsvd" / "index.json").read_text())
    assert index["kind"] == "wsvd" and index["num_samples"] == 3 and index["num_windows"] == 3
    assert "3 of 11 clips kept" in (run / "logs" / "curate_wsvd.log").read_text()
    again = snakemake("--cores", "1", "curate_wsvd", workdir=tmp_path, configfile=config)
    assert "Nothing to be done" in again.stdout + again.stderr


def test_user_videos_dry_run_and_missing_path(tmp_path):
    videos = tmp_path / "my videos"
    videos.mkdir()
    clips = tmp_path / "wsvd_train_clip_frame_ids.pkl"
    clips.write_bytes(b"")
    wsvd = {**WSVD_TEST, "source": "videos", "path": str(videos), "clips": str(clips), "config": None,
            "shards": 8}
    config = write_config(tmp_path / "kitti.yaml", "pipeline_kitti.yaml", wsvd=wsvd)
    result = snakemake("-n", "-p", "--cores", "1", "curate_wsvd", workdir=tmp_path, configfile=config)
    assert result.returncode == 0, result.stdout + result.stderr
    assert job_counts(result) == {"curate_wsvd": 1}
    (command,) = [c for c in _commands(result) if "curate-wsvd" in c]
    assert f"--videos '{videos}'" in command and f"--clips {clips}" in command and "--config" not in command
    assert "--shards 8" in command and "--report results/kitti/reports/curate_wsvd.json" in command
    missing = write_config(tmp_path / "bad.yaml", "pipeline_kitti.yaml", wsvd={**wsvd, "path": None})
    result = snakemake("-n", "--cores", "1", workdir=tmp_path, configfile=missing)
    assert result.returncode != 0 and "wsvd.path" in result.stdout + result.stderr
