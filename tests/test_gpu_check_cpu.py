"""gpu_check/gpu_check.py's CPU path: the same sections as on a GPU, at 32x96 with a tiny network and 2 timed
steps, run as a subprocess; checks the JSON it writes (values present and plausible, no targets judged)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mmsf.utils import precision

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "gpu_check" / "gpu_check.py"


def run_check(out: Path, sections: list[str]) -> tuple[subprocess.CompletedProcess, dict]:
    proc = subprocess.run([sys.executable, str(SCRIPT), "--cpu", "--out", str(out), "--sections",
                           ",".join(sections)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert sorted(p.name for p in out.iterdir()) == ["gpu_check.json"]  # no part or temp file left
    return proc, json.loads((out / "gpu_check.json").read_text())


def positive(value) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def test_cpu_path_writes_every_number(tmp_path):
    # where a GPU is present the cuda tests would run for real inside this test: leave them to gpu_check
    sections = ["forward", "train", "loader"] + ([] if torch.cuda.is_available() else ["tests"])
    proc, result = run_check(tmp_path / "out", sections)
    assert "on the CPU" in proc.stdout and "targets not checked" in proc.stdout
    assert result["complete"] is True and result["mode"] == "cpu" and result["size"] == [32, 96]
    assert result["device"]["name"].startswith("CPU") and result["device"]["torch"] == torch.__version__
    sections_out = result["sections"]
    assert sorted(sections_out) == sorted(sections)
    assert all(s["status"] == "ok" for s in sections_out.values()), sections_out
    if "tests" in sections_out:  # collected and skipped with a reason, none failed
        tests = sections_out["tests"]
        assert tests["failed"] == tests["passed"] == 0 and tests["skipped"] == len(tests["tests"]) >= 8
        assert "test_nccl_process_group_trains" in tests["tests"]

    forward = sections_out["forward"]
    for dtype in ("fp32", "bf16"):
        assert positive(forward[dtype]["ms_per_step"])
        assert forward[dtype]["ms_per_clip"] == pytest.approx(3 * forward[dtype]["ms_per_step"])
    train = sections_out["train"]
    assert train["recipe"] == "configs/experiments/kitti_selfsup.yaml" and train["timed_steps"] == 2
    assert train["amp_bf16"] is precision.cpu_supports_bf16()  # the trainer's CPU choice
    assert train["channels_last"] is False
    for phase in ("detach", "after_detach"):
        assert positive(train[phase]["steps_per_s"]) and positive(train[phase]["peak_gb"])
    loader = sections_out["loader"]
    assert loader["workers"] == 2 and loader["output"] == "uint8" and loader["fed_steps"] == 3
    assert positive(loader["samples_alone_per_s"]) and 0 < loader["gpu_busy"] <= 1.0

    rows = {row["key"]: row for row in result["targets"]}
    assert rows["forward.bf16.ms_per_step"]["measured"] == forward["bf16"]["ms_per_step"]
    assert rows["loader.gpu_busy"]["target"] == ">= 0.9"
    assert rows["compiled.bf16.compiled_ms_per_step"]["measured"] is None  # not run here
    assert all(row["met"] is None for row in rows.values())  # targets are GPU targets


@pytest.mark.slow
def test_cpu_path_compiles(tmp_path):
    """torch.compile through dynamo (the ``eager`` backend on the CPU), timed against the eager model."""
    _, result = run_check(tmp_path / "out", ["compiled"])
    compiled = result["sections"]["compiled"]
    assert compiled["status"] == "ok" and compiled["backend"] == "eager"
    assert positive(compiled["fp32"]["compile_s"]) and positive(compiled["fp32"]["eager_over_compiled"])
    assert positive(compiled["fp32"]["compiled_ms_per_step"])
