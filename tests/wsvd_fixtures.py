"""Shared tiny synthetic WSVD set for tests/test_wsvd_*.py, rendered once per test process."""

from __future__ import annotations

import json
from pathlib import Path

from mmsf.data.wsvd.curate import curate_wsvd
from mmsf.data.wsvd.filters import CurationConfig
from mmsf.synth.stereo_video import make_synthetic_wsvd

# 2 x 96x64 views: the resolution minimum must sit between the low-resolution video (48x32) and the
# letterboxed one (88x52 after cropping); everything else keeps the defaults of real web videos.
TEST_CONFIG = CurationConfig(min_width=64, min_height=40)
FRAMES = 28  # 7 sampled frames: sequences start at 0 and 2 (every 2nd), one stored sample per clip
_CACHE: dict = {}


def synthetic_set(tmp_path_factory) -> tuple[Path, dict]:
    """(folder, expected.json) of 2 clean videos + one per defect, as videos and frame folders."""
    if "set" not in _CACHE:
        out = tmp_path_factory.mktemp("synth_wsvd")
        _CACHE["set"] = (out, make_synthetic_wsvd(out, frames=FRAMES, layout="both", progress=False))
    return _CACHE["set"]


def curated(tmp_path_factory, *, source: str = "videos", name: str = "a", cfg: CurationConfig = TEST_CONFIG,
            clips: Path | None = None) -> tuple[Path, dict]:
    """(shard dir, report) of one curation run (cached by its arguments)."""
    key = (source, name, cfg, clips)
    if key not in _CACHE:
        data, _ = synthetic_set(tmp_path_factory)
        out = tmp_path_factory.mktemp(f"curated_{source}_{name}")
        inputs = {"videos": data / "videos"} if source == "videos" else {"frames": data / "frames"}
        curate_wsvd(out_dir=out / "shards", report_path=out / "report.json", cfg=cfg, clip_list=clips,
                    num_shards=2, seed=0, progress=False, **inputs)
        _CACHE[key] = (out / "shards", json.loads((out / "report.json").read_text()))
    return _CACHE[key]


def by_video(report: dict) -> dict[str, dict]:
    return {c["video_id"]: c for c in report["clips"]}
