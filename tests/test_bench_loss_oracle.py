"""bench/loss_oracle.py end to end at a tiny size: real renders, the real loss, its JSON and picture."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import cv2

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _bench():
    sys.path.insert(0, str(BENCH))
    try:
        spec = importlib.util.spec_from_file_location("loss_oracle", BENCH / "loss_oracle.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(BENCH))


def test_loss_oracle_scores_the_truth_below_zero_and_scaled_motion(tmp_path, capsys):
    out = tmp_path / "oracle"
    _bench().main(["--sizes", "32x104", "--clips", "2", "--drives", "2", "--factors", "0", "0.5", "1.5",
                   "--threads", "1", "--out", str(out)])
    result = json.loads(out.with_suffix(".json").read_text())
    mean = result["sizes"]["32x104"]["mean"]
    assert result["factors"] == [0.0, 0.5, 1.0, 1.5]
    for factor in ("0.0", "0.5", "1.5"):
        assert mean["1.0"]["sf"] < mean[factor]["sf"], (factor, mean)
    assert mean["1.0"]["dp"] == mean["0.0"]["dp"]  # the disparity is the truth's in every row
    assert len(result["sizes"]["32x104"]["best_factor_per_clip"]) == 2
    image = cv2.imread(str(out.with_suffix(".png")))
    assert image is not None and image.shape[2] == 3
    assert "| 1.0 | 1.000 |" in capsys.readouterr().out


def test_loss_oracle_scores_a_models_own_outputs(tmp_path):
    ckpt = tmp_path / "untrained.ckpt"
    subprocess.run([sys.executable, "-m", "mmsf", "make-baseline", "--kind", "untrained", "--out", str(ckpt),
                    "--height", "64", "--width", "208", "--preset", "mmsf"], check=True, capture_output=True)
    out = tmp_path / "oracle"
    _bench().main(["--sizes", "64x208", "--clips", "1", "--drives", "1", "--factors", "0", "--threads", "1",
                   "--checkpoint", str(ckpt), "--out", str(out)])
    mean = json.loads(out.with_suffix(".json").read_text())["sizes"]["64x208"]["mean"]
    # the untrained network's scene flow scores worse than the truth, and its own disparity does too
    assert mean["model"]["sf"] > mean["1.0"]["sf"] and mean["model"]["dp"] > mean["1.0"]["dp"]
    hybrid = mean["model disparity, true scene flow"]
    assert hybrid["dp"] == mean["model"]["dp"] and hybrid["sf"] != mean["model"]["sf"]
