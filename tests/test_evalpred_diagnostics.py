"""evaluate's diagnostics: the 10 -> 11 GT scored from the middle step of clip 08..12 and the first step
of clip 09..13 (shards written with --diagnostic-frames), next to the benchmark's last step of 07..11."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from evalpred_fixtures import run_command

from mmsf.commands import evaluate
from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import make_loader
from mmsf.data.shards.index import shard_urls
from mmsf.evaluation import evaluator, loading, metrics
from mmsf.models.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from evalpred_fixtures import make_world

    return make_world(tmp_path_factory.mktemp("diag"))


def test_diagnostic_shards_keep_the_benchmark_window_for_training(world):
    assert loading.shard_frames(world["shards7"]) == list(range(7, 14))
    assert loading.shard_frames(world["shards5"]) == list(range(7, 12))
    # fine-tuning reads 5-frame windows, augmented (random window) or not: always 07..11
    for augment in (False, True):
        cfg = LoaderConfig(height=32, width=96, augment=augment, seed=1, shardshuffle=False)
        for batch in make_loader(shard_urls(world["shards7"]), cfg):
            assert batch.frames == [(7, 8, 9, 10, 11)]
    cfg = LoaderConfig(height=32, width=96, frames=7, augment=False, shardshuffle=False)
    batches = list(make_loader(shard_urls(world["shards7"]), cfg))
    assert [b.frames for b in batches] == [[tuple(range(7, 14))]] * 2
    with pytest.raises(ValueError, match="7-frame windows"):
        list(make_loader(shard_urls(world["shards5"]), cfg))


def test_step_centred_on_frame_10_for_triplet_and_pair_models():
    # frame 10 is window frame 3, 2, 1 of the clips 07..11, 08..12, 09..13
    assert [evaluator.step_at(3, index=i) for i in (3, 2, 1)] == [2, 1, 0]
    assert [evaluator.step_at(4, index=i) for i in (3, 2, 1)] == [3, 2, 1]
    with pytest.raises(ValueError, match="centred on its frame 0"):
        evaluator.step_at(3, index=0)


def _direct_counts(model, world, first):
    """The devkit counts of the step centred on frame 10 of clip first..first+4, by hand."""
    hw = (32, 96)
    acc = metrics.DevkitAccumulator()
    batches, _ = loading.kitti_batches(world["shards7"], hw=hw, frames=7)
    for batch in batches:
        offset = first - 7
        with torch.inference_mode():
            out = model(batch.left[:, offset:offset + 5], batch.k_left)
        step = 10 - first - 1  # the triplet centred on frame 10 (window index 10 - first)
        gt_hw = tuple(batch.gt.disp_occ_0.shape[-2:])
        maps = evaluator.to_gt_resolution(disparity=out.disparity[0][:, step],
                                          sceneflow=out.sceneflow_forward[0][:, step], k=batch.gt.k,
                                          gt_hw=gt_hw)
        est = metrics.FrameEstimate(
            disp_0=maps["disp_0"][0, 0].numpy(), disp_0_valid=np.ones(gt_hw, bool),
            disp_1=maps["disp_1"][0, 0].numpy(), disp_1_valid=np.ones(gt_hw, bool),
            flow=maps["flow"][0].permute(1, 2, 0).numpy(), flow_valid=np.ones(gt_hw, bool))
        acc.add(metrics.frame_counts(gt=evaluator.frame_gt(batch.gt, 0), estimate=est))
    return acc.summary()


def test_evaluate_reports_the_middle_and_first_steps(world, tmp_path):
    common = ["--checkpoint", str(world["ckpt"]), "--device", "cpu", "--quiet", "--runtime-repeats", "0",
              "--no-flip-pp", "--precision", "fp32"]  # compared with an fp32 forward below
    out5, out7 = tmp_path / "m5.json", tmp_path / "m7.json"
    assert run_command(evaluate, [*common, "--data", str(world["shards5"]), "--out", str(out5)]) == 0
    assert run_command(evaluate, [*common, "--data", str(world["shards7"]), "--out", str(out7)]) == 0
    m5, m7 = json.loads(out5.read_text()), json.loads(out7.read_text())
    # the benchmark numbers do not depend on the extra frames
    for key in ("occ", "noc", "occ_result", "EPE", "depth", "temporal_consistency", "num_images"):
        assert m5[key] == m7[key], key
    assert m5["diagnostics"] is None
    diag = m7["diagnostics"]
    assert list(diag) == ["window_07_11", "window_08_12", "window_09_13"]
    assert [(d["position"], d["time_step"], d["frames"][0]) for d in diag.values()] == [
        ("last", 2, 7), ("middle", 1, 8), ("first", 0, 9)]
    assert diag["window_07_11"]["occ"] == m7["occ"]  # the benchmark step, scored again
    model = load_checkpoint(world["ckpt"]).eval()
    for name, first in (("window_08_12", 8), ("window_09_13", 9)):
        direct = _direct_counts(model, world, first)
        for split in ("occ", "noc"):
            for metric in ("D1", "D2", "Fl", "SF"):
                expected = direct[split][metric]["all"]
                assert diag[name][split][metric]["all"] == pytest.approx(expected, abs=1e-9)
        # another clip, another estimate of the same pair
        assert stats_differ(diag[name], diag["window_07_11"])
        stats = diag[name]["flow_stats"]
        assert stats["mean_gt_flow_px"] > 1 and stats["mean_pred_flow_px"] >= 0
        assert -1 <= stats["mean_cosine"] <= 1
    no_diag = tmp_path / "nd.json"
    run_command(evaluate, [*common, "--data", str(world["shards7"]), "--out", str(no_diag),
                           "--no-diagnostics"])
    assert json.loads(no_diag.read_text())["diagnostics"] is None


def stats_differ(a, b):
    return a["flow_stats"]["mean_pred_flow_px"] != b["flow_stats"]["mean_pred_flow_px"]


def test_flow_stats_of_a_known_field():
    gt = np.zeros((2, 3, 2), np.float32)
    gt[..., 0] = 4.0
    est = np.zeros_like(gt)
    est[..., 1] = 1.0  # perpendicular, length 1
    valid = np.ones((2, 3), bool)
    valid[0, 0] = False
    s = evaluator.flow_stats_summary(evaluator.flow_stats_sums(gt_flow=gt, gt_valid=valid, estimate=est))
    assert s == {"mean_pred_flow_px": 1.0, "mean_gt_flow_px": 4.0, "mean_cosine": 0.0, "pixels": 5}
