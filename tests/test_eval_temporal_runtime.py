"""Temporal consistency metric (analytic cases) and the runtime harness."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mmsf.evaluation.runtime import measure_runtime
from mmsf.evaluation.temporal import bilinear_sample, temporal_consistency_sums

H, W = 4, 5


def linear_field(slope_x: float) -> np.ndarray:
    u = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    return np.stack([slope_x * u, np.zeros_like(u), np.ones_like(u)], axis=-1)


def test_identical_constant_flow_is_consistent():
    sf = np.tile(np.array([0.1, -0.2, 1.0]), (H, W, 1))
    flow = np.zeros((H, W, 2))
    total, count = temporal_consistency_sums(
        sf_current=sf, sf_previous=sf, gt_flow=flow, gt_valid=np.ones((H, W), bool)
    )
    assert total == 0.0 and count == H * W


def test_correspondence_follows_gt_flow_backwards():
    prev = linear_field(0.5)  # x component grows by 0.5 m per column
    curr = prev.copy()
    flow = np.zeros((H, W, 2))
    flow[..., 0] = 1.0  # p in frame t was at p - (1, 0) in frame t-1
    valid = np.ones((H, W), bool)
    total, count = temporal_consistency_sums(sf_current=curr, sf_previous=prev, gt_flow=flow, gt_valid=valid)
    assert count == H * (W - 1)  # column 0 maps outside the image
    assert total / count == pytest.approx(0.5)
    flow[..., 0] = 0.5  # half a pixel: bilinear, exact for a linear field
    valid[0, :] = False
    total, count = temporal_consistency_sums(sf_current=curr, sf_previous=prev, gt_flow=flow, gt_valid=valid)
    assert count == (H - 1) * (W - 1) and total / count == pytest.approx(0.25)


def test_bilinear_sample_corners_and_shape_errors():
    img = np.arange(12, dtype=np.float64).reshape(3, 4, 1)
    got = bilinear_sample(img, x=np.array([0.0, 3.0, 1.5]), y=np.array([0.0, 2.0, 0.5]))
    assert got[:, 0].tolist() == [0.0, 11.0, 3.5]
    with pytest.raises(ValueError, match="sf_previous"):
        temporal_consistency_sums(
            sf_current=np.zeros((H, W, 3)),
            sf_previous=np.zeros((H, W, 2)),
            gt_flow=np.zeros((H, W, 2)),
            gt_valid=np.ones((H, W), bool),
        )


def test_runtime_harness_counts_calls_and_reports_median():
    calls = []

    def fn():
        calls.append(torch.is_inference_mode_enabled())

    stats = measure_runtime(fn, device="cpu", warmup=2, repeats=5)
    assert len(calls) == 7 and all(calls)
    assert len(stats["times_s"]) == 5 and stats["min_s"] <= stats["median_s"]
    assert stats["median_s"] == pytest.approx(sorted(stats["times_s"])[2])
    with pytest.raises(ValueError):
        measure_runtime(fn, device="cpu", repeats=0)
