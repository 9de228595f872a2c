"""Run a scene flow model over KITTI 2015-style ClipBatches and pool the evaluation counts.

Prediction follows the released evaluation (losses.py, Eval_SceneFlow_KITTI_Train_Multi): the 5-frame
clip 07..11 is run (with the Monodepth flip post-processing unless disabled), the finest scale of the last
triplet (centre = frame 10) is taken, disparity is resized bilinearly (align_corners=True) to the GT
resolution and multiplied by the GT width, scene flow is only resized (metric units), and the original,
unscaled K valid at the GT resolution (``gt.k``) is used for depth (fx * 0.54 / (d + 1e-4), clamped to [1e-3,
80] m), for the optical flow (projection of the scene flow) and for the disparity at t+1 (the D2 rule).

Diagnostics (not part of the benchmark): the released loss trains the inner flows of a clip only, not
the last time step's forward flow (the "outer" flows of ``mmsf.losses.selfsup``), and the benchmark
reads exactly that flow. When the shards also hold frames 12 and 13 (``mmsf shard-kitti2015
--diagnostic-frames``), the same GT pair 10 -> 11 is also scored from the time step centred on frame
10 of clip 08..12 (the middle step) and of clip 09..13 (the first step), with the same devkit rules,
plus the mean length of the predicted and GT flow and their mean cosine; ``summary()["diagnostics"]``
holds them by window.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from mmsf import geometry
from mmsf.evaluation import metrics
from mmsf.evaluation.runtime import measure_runtime
from mmsf.evaluation.temporal import temporal_consistency_sums
from mmsf.models.postprocess import flip_postprocess
from mmsf.viz import colors, devkit_colors, figures

log = logging.getLogger(__name__)
KITTI_KEY_PREFIX = "kitti2015-"
# The stereo baseline of the depth and of the disparity at t+1 that are scored: KITTI's, whatever the
# shards' calibration says, as the released evaluation hard-wires it (and as the GT depth uses it).
DEPTH_BASELINE_M = geometry.KITTI_BASELINE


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


def prediction_row(pred: ClipPrediction) -> dict:
    """One row of ``evaluate --save-predictions`` (``mmsf.inference.predictions_h5`` layout): the float32 maps
    exactly as scored, at GT resolution, plus the sample key and its KITTI id."""
    return {
        "disparity": pred.disp_0,
        "disparity_next": pred.disp_1,
        "depth": pred.depth,
        "sceneflow": pred.sceneflow,
        "optical_flow": pred.flow,
        "frame_names": pred.key,
        "kitti_id": kitti_id(pred.key),
    }


def kitti_id(key: str) -> int:
    """``kitti2015-000123`` -> 123 (error names the key)."""
    if not key.startswith(KITTI_KEY_PREFIX) or not key[len(KITTI_KEY_PREFIX) :].isdigit():
        raise ValueError(f"sample key {key!r} is not a KITTI 2015 key ({KITTI_KEY_PREFIX}%06d)")
    return int(key[len(KITTI_KEY_PREFIX) :])


def run_model(model: torch.nn.Module, frames: torch.Tensor, k: torch.Tensor, *, flip_pp: bool):
    """Forward (optionally flip post-processed). frames (B, T, 3, H, W), k (B, 3, 3) -> SceneFlowOutput."""
    if flip_pp:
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
    depth = geometry.disp_to_depth(disp, fx, DEPTH_BASELINE_M)
    return {
        "disp_0": disp,
        "disp_1": geometry.disparity_next(disp, sf[:, 2:3], fx, DEPTH_BASELINE_M),
        "depth": depth,
        "flow": geometry.sceneflow_to_flow(sf, depth, k),
        "sceneflow": sf,
    }


def to_numpy_hwc(t: torch.Tensor) -> np.ndarray:
    """(C, H, W) tensor -> (H, W, C) float32 numpy ((H, W) for C = 1)."""
    arr = t.detach().float().cpu().numpy()
    return arr[0] if arr.shape[0] == 1 else np.ascontiguousarray(np.moveaxis(arr, 0, -1))


BENCHMARK_WINDOW = (7, 8, 9, 10, 11)  # the released evaluation's clip; 10 -> 11 is the GT pair
CLIP_LENGTH = len(BENCHMARK_WINDOW)
GT_INDEX = 3  # frame 10 = the 4th stored frame (the shards store 07..11, or 07..13)
# window name -> offset into the stored frames of the 5-frame clip whose step centred on frame 10 is scored
DIAGNOSTIC_WINDOWS = {"window_07_11": 0, "window_08_12": 1, "window_09_13": 2}


def window(batch, offset: int, length: int = CLIP_LENGTH):
    """The ClipBatch cut to its ``length`` stored frames from ``offset`` on (the batch itself when that is
    all of it); a batch too short for the window is an error naming its keys."""
    stored = batch.left.shape[1]
    if offset + length > stored:
        raise ValueError(f"batch {batch.keys}: {stored} frames do not hold a {length}-frame window at "
                         f"offset {offset}")
    if offset == 0 and length == stored:
        return batch
    cut = slice(offset, offset + length)
    frames = [tuple(f)[cut] for f in batch.frames]
    return dataclasses.replace(batch, left=batch.left[:, cut], right=batch.right[:, cut], frames=frames)


def step_at(num_steps: int, *, index: int, length: int = CLIP_LENGTH) -> int:
    """The time step whose reference (centre) frame is frame ``index`` of a ``length``-frame window.

    A model on T frames gives T - 2 triplet steps (reference = window frame t + 1) or T - 1 pair steps
    (reference = window frame t); in general the reference of step t is window frame
    t + T - num_steps - 1.
    """
    t = index - (length - num_steps - 1)
    if not 0 <= t < num_steps:
        raise ValueError(f"no time step of the {num_steps} on a {length}-frame window is centred on its "
                         f"frame {index}")
    return t


@torch.inference_mode()
def predict_batch(model: torch.nn.Module, batch, *, flip_pp: bool = True, offset: int = 0,
                  with_step: bool = False):
    """Predict frame 10 of every sample of a KITTI 2015 ClipBatch (its ``gt`` gives size and K).

    The model runs on the 5-frame clip starting at stored frame ``offset`` (0: the benchmark clip
    07..11, its last time step, as released); with ``offset`` 1 or 2 (shards with the diagnostic frames
    07..13) the time step centred on frame 10 of clip 08..12 or 09..13 is taken.
    ``with_step``: return (predictions, step, number of steps).
    """
    if batch.gt is None:
        raise ValueError(f"batch {batch.keys}: no ground truth (not a KITTI 2015 shard set?)")
    batch = window(batch, offset)
    out = run_model(model, batch.left, batch.k_left, flip_pp=flip_pp)
    disparity, sf_fwd = out.disparity[0], out.sceneflow_forward[0]  # (B, T', C, h, w)
    steps = sf_fwd.shape[1]
    step = steps - 1 if offset == 0 else step_at(steps, index=GT_INDEX - offset)
    gt_hw = tuple(batch.gt.disp_occ_0.shape[-2:])
    k = batch.gt.k.to(disparity.dtype)
    cur = to_gt_resolution(disparity=disparity[:, step], sceneflow=sf_fwd[:, step], k=k, gt_hw=gt_hw)
    prev = sf_fwd[:, step - 1] if step >= 1 else None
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
    return (preds, step, steps) if with_step else preds


def diagnostic_windows(batch) -> list[str]:
    """Names of the ``DIAGNOSTIC_WINDOWS`` a batch holds (all three with frames 07..13, else the
    benchmark's alone)."""
    stored = batch.left.shape[1]
    return [name for name, offset in DIAGNOSTIC_WINDOWS.items() if offset + CLIP_LENGTH <= stored]


def flow_stats_sums(*, gt_flow: np.ndarray, gt_valid: np.ndarray, estimate: np.ndarray) -> dict:
    """Sums over valid GT pixels of |estimate|, |gt| and the cosine between them (px, where both are
    longer than 1e-6 px); for the diagnostics' "is the flow learnt at all" numbers."""
    est = estimate[gt_valid].astype(np.float64)
    ref = gt_flow[gt_valid].astype(np.float64)
    est_len, ref_len = np.linalg.norm(est, axis=-1), np.linalg.norm(ref, axis=-1)
    est_len = np.where(np.isfinite(est_len), est_len, 0.0)
    both = (est_len > 1e-6) & (ref_len > 1e-6)
    cos = (est[both] * ref[both]).sum(-1) / (est_len[both] * ref_len[both])
    return {"pred_len": float(est_len.sum()), "gt_len": float(ref_len.sum()), "pixels": int(gt_valid.sum()),
            "cos": float(cos.sum()), "cos_pixels": int(both.sum())}


def flow_stats_summary(sums: dict) -> dict:
    n, nc = max(sums["pixels"], 1), max(sums["cos_pixels"], 1)
    return {"mean_pred_flow_px": sums["pred_len"] / n, "mean_gt_flow_px": sums["gt_len"] / n,
            "mean_cosine": sums["cos"] / nc if sums["cos_pixels"] else None, "pixels": sums["pixels"]}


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
        # window name -> {"devkit", "flow", "step", "steps", "frames"} (see the module docstring)
        self.diagnostics: dict[str, dict] = {}

    def add_diagnostic(self, name: str, *, gt: metrics.FrameGT, pred: ClipPrediction, step: int, steps: int,
                       frames: tuple[int, ...]) -> None:
        """Count one image of a diagnostic window (devkit counts + flow length / cosine sums)."""
        entry = self.diagnostics.setdefault(name, {
            "devkit": metrics.DevkitAccumulator(),
            "flow": {"pred_len": 0.0, "gt_len": 0.0, "pixels": 0, "cos": 0.0, "cos_pixels": 0},
            "step": step, "steps": steps, "frames": list(frames)})
        entry["devkit"].add(metrics.frame_counts(gt=gt, estimate=pred.estimate()))
        for key, value in flow_stats_sums(gt_flow=gt.flow_occ, gt_valid=gt.flow_occ_valid,
                                          estimate=pred.flow).items():
            entry["flow"][key] += value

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
        out["diagnostics"] = self.diagnostics_summary()
        return out

    def diagnostics_summary(self) -> dict | None:
        """window name -> devkit summary (occ / noc D1, D2, Fl, SF) + flow length / cosine of the time step
        centred on frame 10 of that window; None when no diagnostic window was scored."""
        if not self.diagnostics:
            return None
        out = {}
        for name, entry in self.diagnostics.items():
            step, steps = entry["step"], entry["steps"]
            position = "last" if step == steps - 1 else "first" if step == 0 else "middle"
            devkit = entry["devkit"].summary()
            out[name] = {"frames": entry["frames"], "time_step": step, "time_steps": steps,
                         "position": position, "num_images": devkit["num_images"],
                         **{split: devkit[split] for split in ("occ", "noc", "occ_result", "noc_result")},
                         "flow_stats": flow_stats_summary(entry["flow"])}
        return out


def evaluate_model(model: torch.nn.Module, batches, *, device: torch.device, flip_pp: bool = True,
                   max_samples: int | None = None, diagnostics: bool = True, on_batch=None,
                   on_prediction=None, progress=None) -> EvaluationAccumulator:
    """Score ``model`` on KITTI 2015 ClipBatches (``loading.kitti_batches``): the benchmark clip
    07..11 of every sample and, when the batches hold frames 07..13 and ``diagnostics`` is on, the diagnostic
    windows. ``on_batch(batch)`` sees each batch on the device first, ``on_prediction(batch, b, gt,
    pred)`` each benchmark prediction; ``progress`` (a tqdm) is advanced per image."""
    acc = EvaluationAccumulator()
    seen = 0
    for batch in batches:
        if max_samples is not None and seen >= max_samples:
            break
        batch = batch.to(device)
        if on_batch is not None:
            on_batch(batch)
        count = len(batch.keys) if max_samples is None else min(len(batch.keys), max_samples - seen)
        if batch.gt is None:
            raise ValueError(f"sample {batch.keys[0]}: no ground truth (not a KITTI 2015 shard set?)")
        gts = [frame_gt(batch.gt, b) for b in range(count)]
        for b, pred in enumerate(predict_batch(model, batch, flip_pp=flip_pp)[:count]):
            acc.add(gt=gts[b], pred=pred, fx=float(batch.gt.k[b, 0, 0]))
            if on_prediction is not None:
                on_prediction(batch, b, gts[b], pred)
        if diagnostics:
            for name in diagnostic_windows(batch):
                offset = DIAGNOSTIC_WINDOWS[name]
                preds, step, steps = predict_batch(model, batch, flip_pp=flip_pp, offset=offset,
                                                   with_step=True)
                held = batch.frames[0] if batch.frames else range(7, 7 + batch.left.shape[1])
                frames = tuple(held)[offset:offset + CLIP_LENGTH]
                for b, pred in enumerate(preds[:count]):
                    acc.add_diagnostic(name, gt=gts[b], pred=pred, step=step, steps=steps, frames=frames)
        seen += count
        if progress is not None:
            progress.update(count)
    return acc


def format_diagnostics(diagnostics: dict | None) -> str:
    """One line per diagnostic window: occ D1 / Fl / SF (all) and the flow length / cosine."""
    if not diagnostics:
        return ("diagnostics: none (the shards hold frames 07..11 only; "
                "see shard-kitti2015 --diagnostic-frames)")
    lines = ["diagnostics, GT 10 -> 11 from the time step centred on frame 10 of each clip (occ, all, %):"]
    for d in diagnostics.values():
        f, occ = d["flow_stats"], d["occ"]
        cos = "n/a" if f["mean_cosine"] is None else f"{f['mean_cosine']:.3f}"
        lines.append(
            f"  clip {d['frames'][0]:02d}..{d['frames'][-1]:02d} {d['position']:>6s} step: "
            f"D1 {occ['D1']['all']:6.2f}  Fl {occ['Fl']['all']:6.2f}  SF {occ['SF']['all']:6.2f}"
            f"  |flow| {f['mean_pred_flow_px']:.2f} px vs GT {f['mean_gt_flow_px']:.2f} px, cosine {cos}")
    return "\n".join(lines)


def measure_step_runtime(
    model: torch.nn.Module, batch, *, device: torch.device, warmup: int = 2, repeats: int = 5
) -> dict:
    """Runtime of the plain forward (no flip post-processing) on one clip, per time step (triplet)."""
    batch = window(batch, 0)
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
    """Input frame 10, disparity, optical flow, scene flow colour, the D1 / Fl error maps (the KITTI
    devkit's log colour scale), the GT optical flow and the error scale, in one PNG. Estimated and GT
    flow share one colour scale (the largest GT flow), so that their lengths compare at a glance."""
    image = figures.to_uint8_image(window(batch, 0).left[b, -2].float().cpu().numpy())
    image = cv2.resize(image, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_LINEAR)
    max_flow = float(np.linalg.norm(gt.flow_occ[gt.flow_occ_valid], axis=-1).max(initial=1.0))
    panels = [
        image,
        colors.disparity_to_color(
            pred.disp_0, max_disp=float(gt.disp_occ_0[gt.disp_occ_0_valid].max(initial=1))
        ),
        colors.flow_to_color(pred.flow, max_flow=max_flow),
        colors.sceneflow_to_color(pred.sceneflow),
        figures.disparity_error_map(
            estimate=pred.disp_0, gt=gt.disp_occ_0, valid=gt.disp_occ_0_valid, noc_valid=gt.disp_noc_0_valid
        ),
        figures.flow_error_map(
            estimate=pred.flow, gt=gt.flow_occ, valid=gt.flow_occ_valid, noc_valid=gt.flow_noc_valid
        ),
        colors.flow_to_color(gt.flow_occ, max_flow=max_flow, valid=gt.flow_occ_valid),
        devkit_colors.error_scale(gt.shape[0], gt.shape[1]),
    ]
    labels = ["input (frame 10)", "disparity", "optical flow", "scene flow (LAB)", "D1 error", "Fl error",
              "GT optical flow (occ)", "error scale (devkit)"]
    figures.write_png(path, figures.grid(panels, labels=labels, columns=2))
