"""`mmsf curate-wsvd --jobs N`: byte-identical output for any N, worker errors name the video file."""

from __future__ import annotations

import argparse
import hashlib
import shutil

import pytest
from wsvd_fixtures import synthetic_set

from mmsf.commands import curate_wsvd as command
from mmsf.data.wsvd import curate as wsvd
from mmsf.data.wsvd.curate import resolve_jobs

# the thresholds of wsvd_fixtures.TEST_CONFIG, as the CLI reads them
CONFIG = "min_width: 64\nmin_height: 40\n"


def _cli(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return command.run(parser.parse_args([str(a) for a in argv]))


def _outputs(out) -> dict[str, str]:
    """sha256 of every file the curation wrote (shards, index.json, report JSON, contact sheet)."""
    files = sorted(p for p in out.rglob("*") if p.is_file())
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def test_jobs_1_and_2_write_byte_identical_output(tmp_path_factory, tmp_path):
    data, _ = synthetic_set(tmp_path_factory)
    config = tmp_path / "config.yaml"
    config.write_text(CONFIG)
    digests = {}
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        assert _cli("--videos", data / "videos", "--out", out / "shards", "--report", out / "report.json",
                    "--config", config, "--shards", 2, "--jobs", jobs, "--no-progress") == 0
        digests[jobs] = _outputs(out)
    names = set(digests[1])
    assert {"report.json", "report.png", "shards/index.json"} <= names
    assert len([n for n in names if n.endswith(".tar")]) == 2
    assert digests[1] == digests[2]


def test_unreadable_video_in_a_worker_names_the_file(tmp_path_factory, tmp_path):
    data, _ = synthetic_set(tmp_path_factory)
    videos = tmp_path / "videos"
    videos.mkdir()
    for name in ("clean_0.mp4", "clean_1.mp4"):
        shutil.copy(data / "videos" / name, videos / name)
    broken = videos / "broken.mp4"
    broken.write_bytes(b"\x00\x00\x00\x18ftypmp42 not really a video")
    with pytest.raises(ValueError, match=r"broken\.mp4"):
        wsvd.curate_wsvd(out_dir=tmp_path / "shards", report_path=tmp_path / "report.json",
                         cfg=wsvd.CurationConfig(min_width=64, min_height=40), videos=videos, jobs=2,
                         progress=False, strict=True)  # not strict: dropped (test_reliability_rough_edges)
    assert not (tmp_path / "shards").exists() and not (tmp_path / "report.json").exists()


def test_error_without_the_path_gets_it(tmp_path_factory, tmp_path, monkeypatch):
    data, _ = synthetic_set(tmp_path_factory)

    def fails(*args, **kwargs):
        raise ZeroDivisionError("division by zero")

    # in-process (jobs 1): monkeypatching cannot reach a spawned worker
    monkeypatch.setattr(wsvd, "judge_clip", fails)
    with pytest.raises(RuntimeError, match=r"videos/\w+\.mp4: ZeroDivisionError: division by zero"):
        wsvd.curate_wsvd(out_dir=tmp_path / "shards", report_path=tmp_path / "report.json",
                         cfg=wsvd.CurationConfig(min_width=64, min_height=40), videos=data / "videos",
                         jobs=1, progress=False)


def test_jobs_values(tmp_path, monkeypatch):
    import os

    assert resolve_jobs(3) == 3
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 2, 5}, raising=False)
    assert resolve_jobs(0) == 3  # 0 = the cores this process may run on, not os.cpu_count()
    monkeypatch.undo()
    with pytest.raises(ValueError, match="jobs must be >= 0"):
        resolve_jobs(-1)
    with pytest.raises(ValueError, match="--jobs must be >= 0"):
        _cli("--videos", tmp_path, "--out", tmp_path / "o", "--report", tmp_path / "r.json", "--jobs", -1)
