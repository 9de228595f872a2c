"""Run a scene flow model over KITTI 2015-style ClipBatches and pool the evaluation counts.

Prediction follows the released evaluation (facts §5.1): the 5-frame clip 07..11 is run (with the
Monodepth flip post-processing unless disabled), the finest scale of the last triplet (centre = frame
10) is taken, disparity is resized bilinearly (align_corners=True) to the GT resolution and multiplied
by the GT width, scene flow is only resized (metric units), and the original, unscaled K valid at the
GT resolution (``gt.k``) is used for depth (fx * 0.54 / (d + 1e-4), clamped to [1e-3, 80] m), for the
optical flow (projection of the scene flow) and for the disparity at t+1 (the D2 rule).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mmsf import geometry
from mmsf.evaluation import metrics
from mmsf.evaluation.temporal import temporal_consistency_sums

log = logging.getLogger(__name__)
KITTI_KEY_PREFIX = "kitti2015-"


@dataclass
class ClipPrediction:
    """One sample's prediction at GT resolution (numpy). disp_0, disp_1, depth: (H, W);
    flow: (H, W, 2) px; sceneflow: (H, W, 3) m (10 -> 11); sceneflow_previous: (H, W, 3) m (09 -> 10)
    or None when the model produced a single time step."""

    key: str
    disp_0: np.ndarray
    disp_1: np.ndarray
    depth: np.ndarray
    flow: np.ndarray
    sceneflow: np.ndarray
    sceneflow_previous: np.ndarray | None

    def estimate(self) -> metrics.FrameEstimate:
        """Dense estimate for the devkit counts; non-finite values count as missing (interpolated)."""
        return metrics.FrameEstimate(
            disp_0=self.disp_0,
            disp_0_valid=np.isfinite(self.disp_0),
            disp_1=self.disp_1,
            disp_1_valid=np.isfinite(self.disp_1),
            flow=self.flow,
            flow_valid=np.isfinite(self.flow).all(axis=-1),
        )


def kitti_id(key: str) -> int:
    """``kitti2015-000123`` -> 123 (error names the key)."""
    if not key.startswith(KITTI_KEY_PREFIX) or not key[len(KITTI_KEY_PREFIX) :].isdigit():
        raise ValueError(f"sample key {key!r} is not a KITTI 2015 key ({KITTI_KEY_PREFIX}%06d)")
    return int(key[len(KITTI_KEY_PREFIX) :])


def run_model(model: torch.nn.Module, frames: torch.Tensor, k: torch.Tensor, *, flip_pp: bool):
    """Forward (optionally flip post-processed). frames (B, T, 3, H, W), k (B, 3, 3) -> SceneFlowOutput."""
    if flip_pp:
        from mmsf.models.postprocess import flip_postprocess

        return flip_postprocess(model, frames, k)
    return model(frames, k)


def to_gt_resolution(
    *, disparity: torch.Tensor, sceneflow: torch.Tensor, k: torch.Tensor, gt_hw: tuple[int, int]
) -> dict[str, torch.Tensor]:
    """Scale a finest-scale prediction to GT resolution and derive depth, flow and disp_1.

    Args:
        disparity: (B, 1, h, w) as a fraction of the width; sceneflow: (B, 3, h, w) m;
        k: (B, 3, 3) valid at ``gt_hw`` = (H, W).
    Returns: dict of (B, C, H, W) tensors: disp_0, disp_1, depth, flow, sceneflow.
    """
    disp = F.interpolate(disparity, size=gt_hw, mode="bilinear", align_corners=True) * gt_hw[1]
    sf = F.interpolate(sceneflow, size=gt_hw, mode="bilinear", align_corners=True)
    fx = k[:, 0, 0]
    depth = geometry.disp_to_depth(disp, fx)
    return {
        "disp_0": disp,
        "disp_1": geometry.disparity_next(disp, sf[:, 2:3], fx),
        "depth": depth,
        "flow": geometry.sceneflow_to_flow(sf, depth, k),
        "sceneflow": sf,
    }


def to_numpy_hwc(t: torch.Tensor) -> np.ndarray:
    """(C, H, W) tensor -> (H, W, C) float32 numpy ((H, W) for C = 1)."""
    arr = t.detach().float().cpu().numpy()
    return arr[0] if arr.shape[0] == 1 else np.ascontiguousarray(np.moveaxis(arr, 0, -1))


@torch.inference_mode()
def predict_batch(model: torch.nn.Module, batch, *, flip_pp: bool = True) -> list[ClipPrediction]:
    """Predict frame 10 of every sample of a KITTI 2015 ClipBatch (its ``gt`` gives size and K)."""
    if batch.gt is None:
        raise ValueError(f"batch {batch.keys}: no ground truth (not a KITTI 2015 shard set?)")
    out = run_model(model, batch.left, batch.k_left, flip_pp=flip_pp)
    disparity, sf_fwd = out.disparity[0], out.sceneflow_forward[0]  # (B, T', C, h, w)
    gt_hw = tuple(batch.gt.disp_occ_0.shape[-2:])
    k = batch.gt.k.to(disparity.dtype)
    cur = to_gt_resolution(disparity=disparity[:, -1], sceneflow=sf_fwd[:, -1], k=k, gt_hw=gt_hw)
    prev = sf_fwd[:, -2] if sf_fwd.shape[1] >= 2 else None
    prev = F.interpolate(prev, size=gt_hw, mode="bilinear", align_corners=True) if prev is not None else None
    preds = []
    for b, key in enumerate(batch.keys):
        preds.append(
            ClipPrediction(
                key=key,
                disp_0=to_numpy_hwc(cur["disp_0"][b]),
                disp_1=to_numpy_hwc(cur["disp_1"][b]),
                depth=to_numpy_hwc(cur["depth"][b]),
                flow=to_numpy_hwc(cur["flow"][b]),
                sceneflow=to_numpy_hwc(cur["sceneflow"][b]),
                sceneflow_previous=None if prev is None else to_numpy_hwc(prev[b]),
            )
        )
    return preds


def frame_gt(gt, b: int) -> metrics.FrameGT:
    """Sample ``b`` of a loader ``KittiGT`` (tensors (B, C, H, W)) as numpy ``FrameGT``."""
    maps = {}
    for name in ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1", "flow_occ", "flow_noc"):
        maps[name] = to_numpy_hwc(getattr(gt, name)[b])
        maps[f"{name}_valid"] = getattr(gt, f"{name}_valid")[b, 0].cpu().numpy().astype(bool)
    maps["obj_map"] = gt.obj_map[b, 0].cpu().numpy()
    return metrics.FrameGT(**maps)


class EvaluationAccumulator:
    """Devkit counts plus EPE, depth errors and temporal consistency, all pooled over pixels."""

    def __init__(self) -> None:
        self.devkit = metrics.DevkitAccumulator()
        self.sums = {"epe_occ": [0.0, 0], "epe_noc": [0.0, 0], "tc": [0.0, 0]}
        self.depth = {"abs_rel": 0.0, "sq_rel": 0.0, "sq": 0.0, "count": 0}

    def add(self, *, gt: metrics.FrameGT, pred: ClipPrediction, fx: float) -> dict:
        counts = metrics.frame_counts(gt=gt, estimate=pred.estimate())
        self.devkit.add(counts)
        for split in ("occ", "noc"):
            s, n = metrics.flow_epe_sums(
                gt=getattr(gt, f"flow_{split}"),
                gt_valid=getattr(gt, f"flow_{split}_valid"),
                estimate=pred.flow,
            )
            self.sums[f"epe_{split}"][0] += s
            self.sums[f"epe_{split}"][1] += n
        d = metrics.depth_error_sums(
            gt_disparity=gt.disp_occ_0,
            gt_valid=gt.disp_occ_0_valid,
            pred_depth=pred.depth,
            fx=fx,
            baseline=geometry.KITTI_BASELINE,
        )
        for name in self.depth:
            self.depth[name] += d[name]
        if pred.sceneflow_previous is not None:
            s, n = temporal_consistency_sums(
                sf_current=pred.sceneflow,
                sf_previous=pred.sceneflow_previous,
                gt_flow=gt.flow_occ,
                gt_valid=gt.flow_occ_valid,
            )
            self.sums["tc"][0] += s
            self.sums["tc"][1] += n
        return counts

    def summary(self) -> dict:
        out = self.devkit.summary()
        n = max(self.depth["count"], 1)
        out["depth"] = {
            "abs_rel": self.depth["abs_rel"] / n,
            "sq_rel": self.depth["sq_rel"] / n,
            "rmse": float(np.sqrt(self.depth["sq"] / n)),
            "pixels": self.depth["count"],
        }
        out["EPE"] = {
            split: self.sums[f"epe_{split}"][0] / max(self.sums[f"epe_{split}"][1], 1)
            for split in ("occ", "noc")
        }
        tc_sum, tc_n = self.sums["tc"]
        out["temporal_consistency"] = {"aepe_m": tc_sum / tc_n if tc_n else None, "pixels": tc_n}
        return out


def measure_step_runtime(
    model: torch.nn.Module, batch, *, device: torch.device, warmup: int = 2, repeats: int = 5
) -> dict:
    """Runtime of the plain forward (no flip post-processing) on one clip, per time step (triplet)."""
    from mmsf.evaluation.runtime import measure_runtime

    frames, k = batch.left[:1], batch.k_left[:1]
    with torch.inference_mode():
        steps = model(frames, k).disparity[0].shape[1]
    stats = measure_runtime(lambda: model(frames, k), device=device, warmup=warmup, repeats=repeats)
    stats["time_steps_per_clip"] = int(steps)
    stats["per_time_step_s"] = stats["median_s"] / steps
    stats["input_hw"] = list(frames.shape[-2:])
    stats["device_name"] = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    return stats


def save_pictures(path: Path, *, batch, b: int, gt: metrics.FrameGT, pred: ClipPrediction) -> None:
    """Input frame 10, disparity, optical flow, scene flow colour and D1 / Fl error maps in one PNG."""
    import cv2

    from mmsf.viz import colors, figures

    image = figures.to_uint8_image(batch.left[b, -2].float().cpu().numpy())
    image = cv2.resize(image, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_LINEAR)
    panels = [
        image,
        colors.disparity_to_color(
            pred.disp_0, max_disp=float(gt.disp_occ_0[gt.disp_occ_0_valid].max(initial=1))
        ),
        colors.flow_to_color(pred.flow),
        colors.sceneflow_to_color(pred.sceneflow),
        figures.disparity_error_map(
            estimate=pred.disp_0, gt=gt.disp_occ_0, valid=gt.disp_occ_0_valid, noc_valid=gt.disp_noc_0_valid
        ),
        figures.flow_error_map(
            estimate=pred.flow, gt=gt.flow_occ, valid=gt.flow_occ_valid, noc_valid=gt.flow_noc_valid
        ),
    ]
    labels = ["input (frame 10)", "disparity", "optical flow", "scene flow (LAB)", "D1 error", "Fl error"]
    figures.write_png(path, figures.grid(panels, labels=labels, columns=2))
