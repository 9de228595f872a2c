"""studies/loss_oracle.py end to end at a tiny size: real renders, the real loss, its JSON and picture."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2

SCRIPT = Path(__file__).resolve().parents[1] / "studies" / "loss_oracle.py"


def run_study(*args: str) -> str:
    """``python studies/loss_oracle.py ARGS`` as a user starts it; -> its standard output."""
    proc = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def test_loss_oracle_scores_the_truth_below_zero_and_scaled_motion(tmp_path):
    out = tmp_path / "oracle"
    stdout = run_study("--sizes", "32x104", "--clips", "2", "--drives", "2", "--factors", "0", "0.5", "1.5",
                       "--threads", "1", "--out", str(out))
    result = json.loads(out.with_suffix(".json").read_text())
    mean = result["sizes"]["32x104"]["mean"]
    assert result["factors"] == [0.0, 0.5, 1.0, 1.5]
    for factor in ("0.0", "0.5", "1.5"):
        assert mean["1.0"]["sf"] < mean[factor]["sf"], (factor, mean)
    assert mean["1.0"]["dp"] == mean["0.0"]["dp"]  # the disparity is the truth's in every row
    assert len(result["sizes"]["32x104"]["best_factor_per_clip"]) == 2
    image = cv2.imread(str(out.with_suffix(".png")))
    assert image is not None and image.shape[2] == 3
    assert "| 1.0 | 1.000 |" in stdout


def test_loss_oracle_scores_a_models_own_outputs(tmp_path):
    ckpt = tmp_path / "untrained.ckpt"
    subprocess.run([sys.executable, "-m", "mmsf", "make-baseline", "--kind", "untrained", "--out", str(ckpt),
                    "--height", "64", "--width", "208", "--preset", "mmsf"], check=True, capture_output=True)
    out = tmp_path / "oracle"
    run_study("--sizes", "64x208", "--clips", "1", "--drives", "1", "--factors", "0", "--threads", "1",
              "--checkpoint", str(ckpt), "--out", str(out))
    mean = json.loads(out.with_suffix(".json").read_text())["sizes"]["64x208"]["mean"]
    # the untrained network's scene flow scores worse than the truth, and its own disparity does too
    assert mean["model"]["sf"] > mean["1.0"]["sf"] and mean["model"]["dp"] > mean["1.0"]["dp"]
    hybrid = mean["model disparity, true scene flow"]
    assert hybrid["dp"] == mean["model"]["dp"] and hybrid["sf"] != mean["model"]["sf"]
