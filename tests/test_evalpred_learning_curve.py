"""mmsf train --eval-shards: the devkit metrics of the weights being trained, in-process, every
run.eval_every steps -> train_log.jsonl, TensorBoard and OUT/learning_curve.png."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from evalpred_fixtures import run_command as run_module
from train_fixtures import run_command, tiny_selfsup_config, write_raw_shards

from mmsf.commands import evaluate
from mmsf.evaluation import evaluator, loading, metrics
from mmsf.training import learning_curve


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from evalpred_fixtures import make_world

    root = tmp_path_factory.mktemp("curve")
    out = make_world(root)
    out["raw"] = write_raw_shards(root / "raw", num_clips=4, num_shards=1)
    return out


def _records(path, event):
    return [r for r in (json.loads(line) for line in path.read_text().splitlines()) if r["event"] == event]


def test_train_logs_a_learning_curve_that_matches_evaluate(world, tmp_path):
    config = tiny_selfsup_config(tmp_path / "exp.yaml", total_steps=4, milestones=(3,), ckpt_interval=2,
                                 val_interval=0, eval_every=2, eval_images=2)
    out = tmp_path / "run"
    argv = ["--config", str(config), "--out", str(out), "--train-shards", str(world["raw"]),
            "--eval-shards", str(world["shards7"]), "--device", "cpu"]
    assert run_command("train", argv) == 0
    evals = _records(out / "train_log.jsonl", "eval")
    assert [r["step"] for r in evals] == [0, 2, 4]
    for r in evals:
        assert {"D1", "D2", "Fl", "SF", "EPE", "abs_rel", "Fl_zero_motion", "Fl_middle", "SF_middle",
                "Fl_first", "flow_len_ratio"} <= set(r)
        assert r["images"] == 2
    assert len({r["Fl_zero_motion"] for r in evals}) == 1
    # the last record is what `mmsf evaluate` (no flip post-processing) says about final.ckpt
    m = tmp_path / "m.json"
    run_module(evaluate, ["--checkpoint", str(out / "final.ckpt"), "--data", str(world["shards7"]),
                          "--device", "cpu", "--quiet", "--no-flip-pp", "--max-samples", "2",
                          "--runtime-repeats", "0", "--precision", "fp32",  # as training computes
                          "--out", str(m)])
    summary = json.loads(m.read_text())
    for name in ("D1", "D2", "Fl", "SF"):
        assert evals[-1][name] == summary["occ"][name]["all"], name
    for name in ("D1", "Fl"):  # the moving objects' own curves
        assert evals[-1][f"{name}_fg"] == summary["occ"][name]["fg"], name
    assert 0 < evals[-1]["Fl_fg_zero_motion"] <= 100
    assert evals[-1]["Fl_middle"] == summary["diagnostics"]["window_08_12"]["occ"]["Fl"]["all"]
    # TensorBoard has the curves too
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("eval/Fl")] == [0, 2, 4]
    picture = cv2.imread(str(out / learning_curve.CURVE_PNG))
    assert picture is not None and picture.shape[0] == 3 * 340  # loss, all pixels, the moving objects
    red = np.array(learning_curve.EVAL_CURVES[1][2][::-1])  # BGR on disk
    assert (np.abs(picture.astype(int) - red).sum(-1) == 0).sum() > 50  # the Fl curve is drawn


def test_zero_motion_reference_is_the_devkit_rule(world):
    batches, _ = loading.kitti_batches(world["shards5"], hw=(32, 96))
    for batch in batches:
        gt = evaluator.frame_gt(batch.gt, 0)
        zero = np.zeros(gt.flow_occ.shape, np.float32)
        est = metrics.FrameEstimate(disp_0=gt.disp_occ_0, disp_0_valid=gt.disp_occ_0_valid,
                                    disp_1=gt.disp_occ_1, disp_1_valid=gt.disp_occ_1_valid, flow=zero,
                                    flow_valid=np.ones(gt.shape, bool))
        counts = metrics.frame_counts(gt=gt, estimate=est)["occ"]["Fl"]  # rows bg, fg, all
        assert learning_curve.zero_motion_counts(gt) == (int(counts[2, 0]), int(counts[2, 1]),
                                                         int(counts[1, 0]), int(counts[1, 1]))


def test_plot_log_draws_a_log_and_names_a_bad_one(tmp_path):
    log = tmp_path / "train_log.jsonl"
    lines = [{"event": "start", "step": 0}]
    lines += [{"event": "train", "step": s, "total": 10.0 / s} for s in range(1, 30)]
    lines += [{"event": "eval", "step": s, "D1": 80 - s, "Fl": 90 - s / 2, "SF": 95 - s,
               "Fl_zero_motion": 85.0} for s in (0, 10, 20)]
    log.write_text("\n".join(json.dumps(r) for r in lines) + "\n{\"event\": \"tr")  # half-written last line
    out = learning_curve.plot_log(log, tmp_path / "c.png")
    image = cv2.imread(str(out))
    assert image.shape == (680, 760, 3)
    only_loss = tmp_path / "loss.jsonl"
    only_loss.write_text("\n".join(json.dumps(r) for r in lines[:30]) + "\n")
    assert cv2.imread(str(learning_curve.plot_log(only_loss, tmp_path / "l.png"))).shape == (340, 760, 3)
    empty = tmp_path / "empty.jsonl"
    empty.write_text(json.dumps({"event": "start", "step": 0}) + "\n")
    with pytest.raises(ValueError, match="empty.jsonl: no train or eval records"):
        learning_curve.plot_log(empty, tmp_path / "e.png")
    with pytest.raises(FileNotFoundError, match="nowhere.jsonl: training log not found"):
        learning_curve.plot_log(tmp_path / "nowhere.jsonl", tmp_path / "n.png")


def test_resume_continues_the_curve_and_a_restart_moves_it_aside(world, tmp_path):
    a = tiny_selfsup_config(tmp_path / "a.yaml", total_steps=4, milestones=(3,), ckpt_interval=2,
                            val_interval=0, eval_every=2, eval_images=1, eval_diagnostics=False)
    b = tiny_selfsup_config(tmp_path / "b.yaml", total_steps=4, milestones=(3,), ckpt_interval=2,
                            val_interval=0, eval_every=4, eval_images=1, eval_diagnostics=False)
    out = tmp_path / "run"

    def train(config, *extra):
        argv = ["--config", str(config), "--out", str(out), "--train-shards", str(world["raw"]),
                "--eval-shards", str(world["shards5"]), "--device", "cpu", "--resume", *extra]
        assert run_command("train", argv) == 0

    train(a, "--max-steps", "2")
    train(a)
    evals = _records(out / "train_log.jsonl", "eval")
    assert [r["step"] for r in evals] == [0, 2, 4]
    assert "Fl_middle" not in evals[0]  # 5-frame shards / diagnostics off
    train(b, "--on-config-change", "restart", "--max-steps", "1")
    (stale,) = (out / "stale").iterdir()
    assert (stale / learning_curve.CURVE_PNG).is_file()
    assert [r["step"] for r in _records(out / "train_log.jsonl", "eval")] == [0, 1]
