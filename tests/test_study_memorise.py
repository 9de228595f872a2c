"""studies/memorise.py end to end at a tiny size: a real render of a KITTI 2015-style scene of the
synthetic world, the recipe's model, loss and optimiser on its one clip, the devkit scores, the table and
the picture; and the loss along "the object moves with the background" -> the truth."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "studies" / "memorise.py"


def _run(args: list[str]) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, str(STUDY), "--threads", "1", *args], check=True,
                          capture_output=True, text=True, env=env, cwd=REPO)
    return done.stdout


def _study(tmp_path: Path) -> Path:
    study = {
        "base": "configs/experiments/synthetic_selfsup.yaml",
        # the pipeline's world rendered at half size: the same drives, boxes and scene ids
        "world": {"seed": 0, "drives": 10, "frames": 40, "kitti2015": 40, "height": 64, "width": 208},
        "scene": 4, "first_frame": 7, "sizes": [[32, 104]], "steps": 8, "eval_every": 4,
        "settings": {"recipe": {}, "supervised": {"objective": "supervised"}},
    }
    path = tmp_path / "memorise.yaml"
    path.write_text(yaml.safe_dump(study), encoding="utf-8")
    return path


@pytest.mark.slow
def test_memorise_trains_on_one_clip_and_writes_curves_table_and_picture(tmp_path):
    out = tmp_path / "out"
    table = _run(["--study", str(_study(tmp_path)), "--out", str(out)])
    result = json.loads((out / "study.json").read_text())
    assert set(result["runs"]) == {"32x104/recipe", "32x104/supervised"}
    assert result["zero_motion"]["Fl_fg"] == 100.0  # every moving-box pixel moves > 3 px
    for key, run in result["runs"].items():
        curve = run["curve"]
        assert [p["step"] for p in curve] == [0, 4, 8], key
        # untrained: the disparity is off everywhere and the flow is an outlier on 2/3 of the pixels
        assert curve[0]["bench_D1_all"] > 90.0 and curve[0]["bench_Fl_all"] > 60.0, key
        # measured 34.9 (recipe) and 28.6 (supervised) after 8 steps: the background flow starts to fit
        assert curve[2]["bench_Fl_all"] < 50.0, key
        for p in curve:
            assert 0.0 <= p["bench_Fl_fg"] <= 100.0 and 0.0 <= p["mid_D1_all"] <= 100.0
    supervised = result["runs"]["32x104/supervised"]["curve"]
    # measured: mean loss 549 over steps 0-3, 285 over 4-7; D1-all 100 -> 50
    assert supervised[2]["loss"] < 0.8 * supervised[1]["loss"]
    assert supervised[2]["bench_D1_all"] < 75.0
    assert "| 32x104 | recipe | 8 |" in table and "| 32x104 | supervised | 8 |" in table
    markdown = (out / "study.md").read_text()
    assert table.endswith(markdown + "\n")  # after the training log lines
    image = cv2.imread(str(out / "learning_curve.png"))
    assert image is not None and image.shape[1] == 1000
    # a finished run is kept: a second call trains nothing and prints the same table alone
    assert _run(["--study", str(_study(tmp_path)), "--out", str(out)]) == markdown + "\n"


@pytest.mark.slow
def test_memorise_loss_check_scores_the_truth_below_the_object_moving_with_the_background(tmp_path):
    out = tmp_path / "out"
    text = _run(["--study", str(_study(tmp_path)), "--out", str(out), "--loss-check", "--only", "recipe"])
    rows = json.loads((out / "loss_path.json").read_text())["32x104/recipe"]
    assert rows["moving_pixels"] > 0
    path = rows["path"]
    total = rows["scales"]["all"]["sf"]
    assert total[path.index(1.0)] < total[path.index(0.0)]  # the loss is lower at the truth
    assert set(rows["scales"]) == {"all", "0", "1", "2", "3"}
    assert "| all | sf |" in text


@pytest.mark.slow
def test_the_end_point_error_teaches_the_objects_motion_that_the_robust_penalty_leaves(tmp_path):
    # The supervised control on one clip at the main command's 64x208, 100 steps each: under the released
    # flow penalty (|e| + 0.01)^0.4 the objects keep the background's motion (share of their own motion
    # 0.15 -> 0.18, flat from step 25); under the end-point error they follow it (0.15 -> 0.32 at step 100,
    # 0.60 and Fl-fg 65.4 at step 200; studies/configs/memorise.yaml, 1 thread).
    study = {
        "base": "configs/experiments/synthetic_selfsup.yaml",
        "world": {"seed": 0, "drives": 10, "frames": 40, "kitti2015": 40, "height": 128, "width": 416},
        "scene": 4, "first_frame": 7, "sizes": [[64, 208]], "steps": 100, "eval_every": 50,
        "settings": {"supervised": {"objective": "supervised"},
                     "supervised_epe": {"objective": "supervised_epe"}},
    }
    path = tmp_path / "memorise.yaml"
    path.write_text(yaml.safe_dump(study), encoding="utf-8")
    out = tmp_path / "out"
    _run(["--study", str(path), "--out", str(out)])
    runs = json.loads((out / "study.json").read_text())["runs"]
    robust, epe = (runs[f"64x208/{name}"]["curve"][-1] for name in ("supervised", "supervised_epe"))
    assert robust["step"] == epe["step"] == 100
    assert robust["bench_obj_motion"] < 0.25
    assert epe["bench_obj_motion"] > robust["bench_obj_motion"] + 0.07
    assert epe["bench_EPE_fg"] < robust["bench_EPE_fg"] - 0.5
