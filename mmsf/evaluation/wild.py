"""Evaluation on stereo videos of unknown calibration (``mmsf evaluate-wild``): the left view of each
video, with the ground truth of ``mmsf synth-wsvd --ground-truth`` (``gt/<id>.npz``, see
``mmsf.synth.stereo_video.write_ground_truth``).

Protocol. Every model sees each video as an uncalibrated one: the frames the curation samples (every
``step``-th, the GT's frames), in 5-frame windows, resized to the network resolution, with the
convention camera of the model (``mmsf.wild.camera.convention_intrinsics``, principal point at the
centre: the camera it was trained with; f = 700 px at the video's resolution, what the curated shards
assume, unless the model was trained with its own ``convention_focal_per_width``) or, for the models
named in ``infer_camera``, the camera ``mmsf infer`` gives a model without intrinsics (KITTI's
f = 0.58 W: a model trained on KITTI-like data sees the geometry it knows); flip post-processed. The
last time step of a window (centre = its 4th frame, flow to the 5th) is scored, as ``mmsf evaluate``.

* **scale-invariant depth**: the depth of a model is right only up to an unknown factor (the camera is
  unknown), so the factor is recovered per video as median(GT) / median(prediction) over all of the
  video's scored pixels and applied before abs rel, sq rel, RMSE and a1 (delta < 1.25) are pooled over
  all pixels of all videos; ``abs_rel_frame`` recovers it per frame instead (monocular-depth convention).
  Depth is not clamped (a model of the assumed camera may put a far street at hundreds of "metres").
* **Fl**: optical flow needs no scale. KITTI's outlier rule (EPE > 3 px and > 5 % of |GT|) and EPE over
  the GT's valid flow pixels, at the video's resolution.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from mmsf import geometry
from mmsf.evaluation import loading
from mmsf.evaluation.evaluator import run_model
from mmsf.inference.sources import DEFAULT_FX_PER_WIDTH
from mmsf.wild.camera import convention_focal_per_width, convention_intrinsics, is_up_to_scale

CLIP_FRAMES = 5
A1_THRESHOLD = 1.25
FL_ABS_PX, FL_REL = 3.0, 0.05


def load_ground_truth(path: Path) -> dict[str, np.ndarray]:
    """The arrays of one ``gt/<id>.npz`` (checked: every key present, shapes consistent)."""
    keys = ("k", "baseline", "step", "frames", "depth", "depth_valid", "flow", "flow_valid")
    try:
        with np.load(path) as z:
            gt = {k: z[k] for k in keys}
    except KeyError as exc:
        raise ValueError(f"{path}: ground truth lacks {exc}; expected keys {', '.join(keys)}") from None
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable ground-truth .npz ({exc})") from None
    n = len(gt["frames"])
    if (
        gt["depth"].shape[0] != n - 1
        or gt["flow"].shape[:3] != gt["depth"].shape
        or gt["flow"].shape[-1] != 2
    ):
        raise ValueError(
            f"{path}: inconsistent shapes: frames {n}, depth {gt['depth'].shape}, flow "
            f"{gt['flow'].shape} (need depth (N-1, H, W), flow (N-1, H, W, 2))"
        )
    return gt


def read_left_frames(video: Path, frames: list[int]) -> list[np.ndarray]:
    """RGB uint8 left halves of the side-by-side ``video`` at the frame indices ``frames``."""
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise ValueError(f"{video}: cannot open the video")
    wanted, out, index = set(frames), {}, 0
    try:
        while len(out) < len(wanted):
            ok, frame = cap.read()
            if not ok:
                break
            if index in wanted:
                out[index] = np.ascontiguousarray(frame[:, : frame.shape[1] // 2, ::-1])
            index += 1
    finally:
        cap.release()
    missing = sorted(wanted - set(out))
    if missing:
        raise ValueError(f"{video}: has {index} frames, the ground truth needs frame(s) {missing[:5]}")
    return [out[i] for i in frames]


def find_video(videos: Path, video_id: str) -> Path:
    found = sorted(p for p in Path(videos).glob(f"{video_id}.*") if p.suffix in (".mp4", ".avi", ".mkv"))
    if not found:
        raise FileNotFoundError(
            f"{videos}: no video {video_id}.mp4/.avi/.mkv for ground truth {video_id}.npz"
        )
    return found[0]


def camera(kind: str, *, height: int, width: int, model=None) -> np.ndarray:
    """K (3, 3) at (height, width): ``convention`` (``model``'s convention camera, 700 px without one) or
    ``infer`` (``mmsf infer``'s default)."""
    if kind == "convention":
        focal = None if model is None else convention_focal_per_width(model)
        return convention_intrinsics(height=height, width=width, focal_per_width=focal)
    if kind == "infer":
        f = DEFAULT_FX_PER_WIDTH * width
        return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    raise ValueError(f"unknown camera {kind!r}; expected convention or infer")


@torch.inference_mode()
def predict_video(
    model,
    frames: list[np.ndarray],
    *,
    hw: tuple[int, int],
    device,
    flip_pp: bool,
    camera_kind: str = "convention",
) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(index of the scored sampled frame, depth (H, W), flow (H, W, 2)) per 5-frame window, at the
    video's resolution, in the model's own units (``camera_kind``: see ``camera``)."""
    h0, w0 = frames[0].shape[:2]
    k_orig = camera(camera_kind, height=h0, width=w0, model=model)
    k_orig = torch.as_tensor(k_orig, dtype=torch.float32, device=device)[None]
    k_net = torch.as_tensor(
        geometry.resize_intrinsics(k_orig[0].cpu().numpy(), (h0, w0), hw), dtype=torch.float32, device=device
    )[None]
    video = torch.from_numpy(np.stack(frames)).to(device).permute(0, 3, 1, 2).float() / 255.0
    video = F.interpolate(video, size=hw, mode="bilinear", align_corners=False)
    baseline = float(getattr(model, "baseline", geometry.KITTI_BASELINE))
    results = []
    for start in range(len(frames) - CLIP_FRAMES + 1):
        pred = run_model(model, video[start : start + CLIP_FRAMES][None], k_net, flip_pp=flip_pp)
        disp = (
            F.interpolate(
                pred.disparity[0][:, -1].float(), size=(h0, w0), mode="bilinear", align_corners=True
            )
            * w0
        )
        sf = F.interpolate(
            pred.sceneflow_forward[0][:, -1].float(), size=(h0, w0), mode="bilinear", align_corners=True
        )
        depth = geometry.disp_to_depth(disp.clamp(min=1e-3), k_orig[:, 0, 0], baseline, clamp=False)
        flow = geometry.sceneflow_to_flow(sf, depth, k_orig)
        results.append(
            (start + CLIP_FRAMES - 2, depth[0, 0].cpu().numpy(), flow[0].permute(1, 2, 0).cpu().numpy())
        )
    return results


def _depth_errors(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    ratio = np.maximum(pred / gt, gt / pred)
    diff = pred - gt
    return {
        "abs_rel": float((np.abs(diff) / gt).sum()),
        "sq_rel": float((diff**2 / gt).sum()),
        "sq": float((diff**2).sum()),
        "a1": float((ratio < A1_THRESHOLD).sum()),
        "count": gt.size,
    }


def score_video(gt: dict[str, np.ndarray], predictions) -> dict:
    """Sums of one video's errors (see the module docstring) and its recovered scale."""
    gts, preds, per_frame = [], [], {"abs_rel": 0.0, "count": 0}
    fl = {"outliers": 0, "epe": 0.0, "count": 0}
    for index, depth, flow in predictions:
        valid = gt["depth_valid"][index] & np.isfinite(depth) & (depth > 0)
        g, p = gt["depth"][index][valid].astype(np.float64), depth[valid].astype(np.float64)
        gts.append(g)
        preds.append(p)
        if g.size:
            s = np.median(g) / np.median(p)
            per_frame["abs_rel"] += float((np.abs(s * p - g) / g).sum())
            per_frame["count"] += g.size
        fvalid = gt["flow_valid"][index]
        epe = np.linalg.norm(flow.astype(np.float64) - gt["flow"][index], axis=-1)[fvalid]
        mag = np.linalg.norm(gt["flow"][index].astype(np.float64), axis=-1)[fvalid]
        fl["outliers"] += int(((epe > FL_ABS_PX) & (epe > FL_REL * mag)).sum())
        fl["epe"] += float(epe.sum())
        fl["count"] += int(fvalid.sum())
    g, p = np.concatenate(gts), np.concatenate(preds)
    scale = float(np.median(g) / np.median(p)) if g.size else float("nan")
    depth = (
        _depth_errors(g, scale * p)
        if g.size
        else {"abs_rel": 0.0, "sq_rel": 0.0, "sq": 0.0, "a1": 0.0, "count": 0}
    )
    return {"scale": scale, "depth": depth, "depth_frame": per_frame, "flow": fl}


def _rates(sums: list[dict]) -> dict[str, float]:
    def total(part, key):
        return sum(s[part][key] for s in sums)

    n_d, n_f, n_pf = total("depth", "count"), total("flow", "count"), total("depth_frame", "count")
    nan = float("nan")
    return {
        "abs_rel": total("depth", "abs_rel") / n_d if n_d else nan,
        "sq_rel": total("depth", "sq_rel") / n_d if n_d else nan,
        "rmse": math.sqrt(total("depth", "sq") / n_d) if n_d else nan,
        "a1": total("depth", "a1") / n_d if n_d else nan,
        "abs_rel_frame": total("depth_frame", "abs_rel") / n_pf if n_pf else nan,
        "Fl": 100.0 * total("flow", "outliers") / n_f if n_f else nan,
        "EPE": total("flow", "epe") / n_f if n_f else nan,
        "depth_pixels": n_d,
        "flow_pixels": n_f,
    }


def evaluate_wild(
    *,
    checkpoints: dict[str, Path],
    videos: Path,
    gt_dir: Path,
    device,
    hw: tuple[int, int] | None,
    flip_pp: bool = True,
    progress: bool = True,
    infer_camera: tuple[str, ...] = (),
) -> dict:
    """Metrics of every named checkpoint on every video with a ground-truth file in ``gt_dir``;
    the models named in ``infer_camera`` get ``mmsf infer``'s default camera, the others the convention."""
    gt_files = sorted(Path(gt_dir).glob("*.npz"))
    if not gt_files:
        raise FileNotFoundError(f"{gt_dir}: no ground-truth .npz files (mmsf synth-wsvd --ground-truth)")
    data = []
    for path in gt_files:
        gt = load_ground_truth(path)
        if len(gt["frames"]) < CLIP_FRAMES:
            raise ValueError(f"{path}: {len(gt['frames'])} ground-truth frames, a window needs {CLIP_FRAMES}")
        video = find_video(videos, path.stem)
        data.append((path.stem, gt, read_left_frames(video, [int(i) for i in gt["frames"]])))
    record = {
        "videos": {},
        "models": {},
        "flip_pp": flip_pp,
        "protocol": "left view, frames every GT step, 5-frame windows, last time step scored; camera "
        "(per model): convention = the model's convention_focal_per_width x W, or f 700 px at the video "
        "resolution without one, infer = f 0.58 W (mmsf infer's "
        "default), centre principal point; depth median-scaled per video (abs_rel_frame: per frame); "
        "Fl = KITTI outlier rule",
    }
    for vid, gt, frames in data:
        h0, w0 = frames[0].shape[:2]
        record["videos"][vid] = {
            "focal_px": float(gt["k"][0, 0]),
            "baseline_m": float(gt["baseline"]),
            "focal_per_width": float(gt["k"][0, 0]) / w0,
            "size": [h0, w0],
            "step": int(gt["step"]),
            "windows": len(frames) - CLIP_FRAMES + 1,
        }
    groups = {name: run_group(name) for name in checkpoints}
    unknown = sorted(set(infer_camera) - set(checkpoints) - set(groups.values()))
    if unknown:
        raise ValueError(
            f"--infer-camera names no evaluated model: {unknown} (models: {sorted(checkpoints)})"
        )
    for name, ckpt in tqdm(checkpoints.items(), desc="evaluate-wild", unit="model", disable=not progress):
        kind = "infer" if name in infer_camera or groups[name] in infer_camera else "convention"
        model, checkpoint = loading.load_model(ckpt, device)
        net_hw = hw or loading.network_hw(checkpoint.extra, height=None, width=None, checkpoint=ckpt)
        per_video = {}
        for vid, gt, frames in data:
            per_video[vid] = score_video(
                gt, predict_video(model, frames, hw=net_hw, device=device, flip_pp=flip_pp, camera_kind=kind)
            )
        record["models"][name] = {
            "checkpoint": str(ckpt),
            "sha256": checkpoint.sha256,
            "up_to_scale": is_up_to_scale(model),
            "network_hw": list(net_hw),
            "camera": kind,
            "convention_focal_per_width": convention_focal_per_width(model),
            **_rates(list(per_video.values())),
            "per_video": {
                vid: {
                    "scale": s["scale"],
                    **{k: v for k, v in _rates([s]).items() if k in ("abs_rel", "Fl", "EPE")},
                }
                for vid, s in per_video.items()
            },
        }
    record["summary"] = summarize_runs(record["models"])
    return record


SUMMARY_METRICS = ("abs_rel", "sq_rel", "rmse", "a1", "abs_rel_frame", "Fl", "EPE")


def run_group(name: str) -> str:
    """The model a run belongs to: ``NAME@K`` is training run (seed replica) K of model NAME; a name
    without ``@`` is a model of one run."""
    base, sep, seed = name.partition("@")
    if sep and (not base or not seed.isdigit()):
        raise ValueError(f"model name {name!r}: expected NAME or NAME@K with an integer K (a seed replica)")
    return base


def summarize_runs(models: dict[str, dict]) -> dict[str, dict]:
    """Per model (``run_group``): its runs, and the mean, min and max of every ``SUMMARY_METRICS`` over
    them (one run: all three are its value)."""
    groups: dict[str, list[str]] = {}
    for name in models:
        groups.setdefault(run_group(name), []).append(name)
    out = {}
    for base, names in groups.items():
        values = {c: [float(models[n][c]) for n in names] for c in SUMMARY_METRICS}
        out[base] = {"runs": names,
                     "mean": {c: float(np.mean(v)) for c, v in values.items()},
                     "min": {c: float(np.min(v)) for c, v in values.items()},
                     "max": {c: float(np.max(v)) for c, v in values.items()}}
    return out


def format_table(record: dict) -> str:
    """Every run, then (where a model has several runs) its mean ± half the range over them."""
    cols = SUMMARY_METRICS
    lines = [f"{'model':18s}" + "".join(f"{c:>16s}" for c in cols)]
    for name, m in record["models"].items():
        lines.append(f"{name:18s}" + "".join(f"{m[c]:16.4f}" for c in cols))
    for base, g in record.get("summary", {}).items():
        if len(g["runs"]) > 1:
            cells = "".join(f"{g['mean'][c]:9.4f} ±{(g['max'][c] - g['min'][c]) / 2:<6.3f}" for c in cols)
            lines.append(f"{base + ' (' + str(len(g['runs'])) + ' runs)':18s}{cells}")
    return "\n".join(lines)
