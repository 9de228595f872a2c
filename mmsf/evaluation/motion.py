"""Scores of the camera/object motion split (pure functions of arrays).

* Camera motion, per frame pair (the relative pose error of odometry benchmarks): both motions are
  given as ``(R, t)`` mapping frame-t camera coordinates into frame t+1's (``CameraMotion``); they are
  turned into the camera's pose changes ``P = [R^T | -R^T t]`` and compared as ``E = P_pred^-1 P_gt``
  (the KITTI odometry devkit's error of a frame pair): translation error |t_E| (m), relative to the
  ground-truth step length, rotation error = angle of R_E (degrees).
* Moving mask: IoU, F1, precision, recall against the moving-object mask.
* Object speed: every ground-truth moving object is matched to the predicted region covering most of
  its pixels (matched when it covers at least ``min_overlap`` of them); an object no region matches is
  predicted static (0 m/s). Error = |speed_pred - speed_gt| (m/s).

The ground-truth moving mask: KITTI 2015's ``obj_map`` marks objects (vehicles) whether they move or
are parked, so an object counts as moving only when the median norm of its ground-truth object motion
(``residual = R^T (X + F - t) - X`` with the true R, t, X, F) exceeds ``min_displacement`` per frame.
In the synthetic world every ``obj_map`` id is a moving box (static boxes carry id 0), so there the
rule keeps all ids; it is still applied, so the same code scores real KITTI (with its OXTS poses).

The trivial baseline "everything static" (``score_static_baseline``): the camera does not move (R = I,
t = 0: translation error = the true step length, relative error 1, rotation error = the true
rotation angle), no pixel moves (IoU = F1 = 0 wherever something moves) and every object stands still
(speed error = its true speed). A stronger baseline for the camera alone is the fit that assumes the
whole world static (every valid pixel in one weighted least-squares fit, no robust loop):
``MotionSettings(ransac_iterations=0, refine_iterations=0)``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from mmsf.inference.motion import MotionSettings, analyse_step, check_fps, fit_camera_motion, object_motion

__all__ = ["CameraMotionError", "MaskScores", "ObjectSpeed", "SpeedScores", "camera_motion_error",
           "gt_moving_objects", "gt_object_speeds", "mask_scores", "object_motion", "rotation_angle_deg",
           "StepScores", "score_static_baseline", "score_step", "speed_errors", "kitti_gt_sceneflow",
           "MotionAccumulator", "REFERENCE_NOTE"]


@dataclass(frozen=True)
class CameraMotionError:
    translation: float  # m
    translation_relative: float  # translation / |true step| (nan when the camera stands still)
    rotation: float  # degrees


@dataclass(frozen=True)
class MaskScores:
    iou: float  # nan when neither mask has a pixel
    f1: float
    precision: float  # nan when nothing is predicted moving
    recall: float  # nan when nothing moves
    true_positives: int
    false_positives: int
    false_negatives: int


@dataclass(frozen=True)
class ObjectSpeed:
    object_id: int
    gt_speed: float  # m/s
    pred_speed: float  # m/s; 0 when unmatched
    region: int  # matched region label, 0 = none
    overlap: float  # share of the object's pixels the region covers
    error: float  # |pred - gt| m/s


@dataclass(frozen=True)
class SpeedScores:
    objects: tuple[ObjectSpeed, ...]
    mean_error: float  # m/s over all ground-truth moving objects (nan when there is none)
    matched: int


def rotation_angle_deg(r: np.ndarray) -> float:
    """Angle (degrees) of a rotation matrix; robust to rounding just outside [-1, 1]."""
    c = (np.trace(r) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, float(c)))))


def _pose_change(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = np.asarray(r).T
    out[:3, 3] = -np.asarray(r).T @ np.asarray(t)
    return out


def camera_motion_error(rotation, translation, gt_rotation, gt_translation) -> CameraMotionError:
    """Error of one frame pair (see the module docstring); all inputs map frame t into frame t+1."""
    pred, gt = _pose_change(rotation, translation), _pose_change(gt_rotation, gt_translation)
    e = np.linalg.inv(pred) @ gt
    err = float(np.linalg.norm(e[:3, 3]))
    step = float(np.linalg.norm(gt_translation))
    return CameraMotionError(translation=err, translation_relative=err / step if step > 1e-9 else math.nan,
                             rotation=rotation_angle_deg(e[:3, :3]))


def mask_scores(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> MaskScores:
    """IoU / F1 of a predicted moving mask (H, W) bool against the ground truth, over ``valid`` pixels."""
    pred, gt = np.asarray(pred, bool), np.asarray(gt, bool)
    if pred.shape != gt.shape:
        raise ValueError(f"mask shapes differ: prediction {pred.shape}, ground truth {gt.shape}")
    if valid is not None:
        pred, gt = pred & valid, gt & valid
    tp, fp, fn = int((pred & gt).sum()), int((pred & ~gt).sum()), int((~pred & gt).sum())

    def ratio(a: int, b: int) -> float:
        return a / b if b else math.nan

    return MaskScores(iou=ratio(tp, tp + fp + fn), f1=ratio(2 * tp, 2 * tp + fp + fn),
                      precision=ratio(tp, tp + fp), recall=ratio(tp, tp + fn),
                      true_positives=tp, false_positives=fp, false_negatives=fn)


def gt_moving_objects(obj_map: np.ndarray, gt_residual: np.ndarray, valid: np.ndarray, *,
                      min_displacement: float = 0.05) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """The moving mask (H, W) bool and {id: pixel mask} of the objects of ``obj_map`` (H, W) that move:
    median |gt_residual| (3, H, W) over the object's ``valid`` pixels above ``min_displacement``
    (m per frame; 0.05 m = 0.5 m/s at 10 Hz)."""
    norm = np.linalg.norm(gt_residual, axis=0)
    objects = {}
    for i in np.unique(obj_map[valid & (obj_map > 0)]):
        sel = (obj_map == i) & valid
        if np.median(norm[sel]) > min_displacement:
            objects[int(i)] = sel
    mask = np.zeros(obj_map.shape, bool)
    for sel in objects.values():
        mask |= sel
    return mask, objects


def gt_object_speeds(objects: dict[int, np.ndarray], gt_residual: np.ndarray, fps: float) -> dict[int, float]:
    """m/s of each object: |mean object motion over its pixels| * fps (the predicted regions' rule)."""
    return {i: float(np.linalg.norm(gt_residual[:, sel].mean(1))) * fps for i, sel in objects.items()}


def speed_errors(labels: np.ndarray, region_speeds: dict[int, float], objects: dict[int, np.ndarray],
                 gt_speeds: dict[int, float], *, min_overlap: float = 0.5) -> SpeedScores:
    """Speed error per ground-truth moving object (matching rule in the module docstring).

    labels: (H, W) int region labels (0 = none); region_speeds: {label: m/s}."""
    rows = []
    for i, sel in sorted(objects.items()):
        covered = labels[sel]
        covered = covered[covered > 0]
        region, overlap = 0, 0.0
        if covered.size:
            ids, counts = np.unique(covered, return_counts=True)
            best = int(np.argmax(counts))
            region, overlap = int(ids[best]), float(counts[best]) / int(sel.sum())
        if overlap < min_overlap:
            region = 0
        pred = region_speeds.get(region, 0.0) if region else 0.0
        rows.append(ObjectSpeed(object_id=i, gt_speed=gt_speeds[i], pred_speed=pred, region=region,
                                overlap=overlap, error=abs(pred - gt_speeds[i])))
    mean = float(np.mean([r.error for r in rows])) if rows else math.nan
    return SpeedScores(objects=tuple(rows), mean_error=mean, matched=sum(r.region > 0 for r in rows))


@dataclass(frozen=True)
class StepScores:
    camera: CameraMotionError
    mask: MaskScores
    speed: SpeedScores
    reliable: bool  # the prediction's own verdict (always True for the baseline)


def score_step(rotation, translation, moving: np.ndarray, labels: np.ndarray, region_speeds: dict[int, float],
               *, gt_rotation, gt_translation, gt_points, gt_sceneflow, obj_map: np.ndarray,
               gt_valid: np.ndarray, fps: float, reliable: bool = True, min_displacement: float = 0.05,
               min_overlap: float = 0.5) -> StepScores:
    """All scores of one step. Prediction: camera motion (R, t), moving mask and region labels (H, W),
    {label: speed m/s}. Ground truth: camera motion, points and forward scene flow (3, H, W), the
    ``obj_map`` (H, W) and where the ground truth holds (``gt_valid``, H x W bool)."""
    gt_residual = object_motion(gt_points, gt_sceneflow, gt_rotation, gt_translation)
    gt_mask, objects = gt_moving_objects(obj_map, gt_residual, gt_valid, min_displacement=min_displacement)
    speeds = gt_object_speeds(objects, gt_residual, fps)
    return StepScores(
        camera=camera_motion_error(rotation, translation, gt_rotation, gt_translation),
        mask=mask_scores(moving, gt_mask, gt_valid),
        speed=speed_errors(labels, region_speeds, objects, speeds, min_overlap=min_overlap),
        reliable=reliable)


def score_static_baseline(shape: tuple[int, int], **gt) -> StepScores:
    """``score_step`` of "everything static" (R = I, t = 0, nothing moving) with the same ground truth."""
    return score_step(np.eye(3), np.zeros(3), np.zeros(shape, bool), np.zeros(shape, np.int32), {}, **gt)


# ------------------------------------------------------------------ KITTI 2015 ground truth (evaluate)
def kitti_gt_sceneflow(gt, k: np.ndarray, *, baseline: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points X (3, H, W) m of frame 10 and forward scene flow F (3, H, W) m of a KITTI 2015 ground truth
    (``metrics.FrameGT``): X back-projects ``disp_occ_0`` at each pixel p, X + F back-projects
    ``disp_occ_1`` (the disparity at t+1 of the point seen at p, in frame-10 coordinates) at p + flow, in
    frame 11's camera coordinates. Returns X, F and where all three maps hold (H, W) bool; depth =
    fx * baseline / d, as evaluate's depth errors."""
    k = np.asarray(k, np.float64)
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    d0, d1 = np.asarray(gt.disp_occ_0, np.float64), np.asarray(gt.disp_occ_1, np.float64)
    flow = np.asarray(gt.flow_occ, np.float64)
    valid = gt.disp_occ_0_valid & gt.disp_occ_1_valid & gt.flow_occ_valid & (d0 > 0) & (d1 > 0)
    h, w = d0.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        z0 = np.where(valid, fx * baseline / d0, 0.0)
        z1 = np.where(valid, fx * baseline / d1, 0.0)
    u1, v1 = u + np.where(valid, flow[..., 0], 0.0), v + np.where(valid, flow[..., 1], 0.0)
    x0 = np.stack([(u - cx) / fx * z0, (v - cy) / fy * z0, z0])
    x1 = np.stack([(u1 - cx) / fx * z1, (v1 - cy) / fy * z1, z1])
    return x0, x1 - x0, valid


def _finite(value):
    """``value`` with every non-finite float replaced by None (strict JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _nanmean(values) -> float | None:
    values = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(values)) if values else None


def _nanmedian(values) -> float | None:
    values = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.median(values)) if values else None


def _translation_direction_deg(t_pred: np.ndarray, t_gt: np.ndarray) -> float:
    """Angle (degrees) between the predicted and the true step direction: free of the unit, so it also
    scores up-to-scale models (nan when either step is ~0)."""
    a, b = np.linalg.norm(t_pred), np.linalg.norm(t_gt)
    if a < 1e-9 or b < 1e-9:
        return math.nan
    return math.degrees(math.acos(min(1.0, max(-1.0, float(t_pred @ t_gt / (a * b))))))


REFERENCE_NOTE = ("camera motion of each image: the rigid fit (mmsf.inference.motion.fit_camera_motion, "
                  "default settings) to the ground-truth scene flow of its background pixels (obj_map 0), "
                  "derived from disp_occ_0, disp_occ_1 and flow_occ; the KITTI 2015 scene flow set carries "
                  "no poses. Moving objects: obj_map ids whose median true object motion exceeds 0.05 m "
                  "per frame")


class MotionAccumulator:
    """The ``motion`` section of ``mmsf evaluate``'s metrics: per image the camera/object motion split of
    the prediction (``analyse_step`` on the scored depth and scene flow) and of "everything static",
    scored against the reference of ``kitti_gt_sceneflow`` + ``REFERENCE_NOTE``. Masks are pooled over
    pixels (like the devkit's counts), camera and speed errors averaged over images / objects."""

    def __init__(self, *, fps: float, baseline: float, up_to_scale: bool = False,
                 settings: MotionSettings | None = None) -> None:
        self.fps, self.baseline, self.up_to_scale = check_fps(fps), baseline, up_to_scale
        self.settings = settings or MotionSettings()
        self.rows: list[dict] = []
        self.seconds = 0.0

    def add(self, key: str, *, gt, k: np.ndarray, depth: np.ndarray, sceneflow: np.ndarray) -> dict:
        """Score one image: ``gt`` a ``metrics.FrameGT``, ``k`` (3, 3) at its resolution, the predicted
        ``depth`` (H, W) m and forward ``sceneflow`` (H, W, 3) m. Returns (and keeps) its row."""
        points, flow, valid = kitti_gt_sceneflow(gt, k, baseline=self.baseline)
        background = valid & (np.asarray(gt.obj_map) == 0)
        ref = fit_camera_motion(points, flow, settings=self.settings, valid=background)
        truth = dict(gt_rotation=ref.rotation, gt_translation=ref.translation, gt_points=points,
                     gt_sceneflow=flow, obj_map=np.asarray(gt.obj_map), gt_valid=valid, fps=self.fps)
        start = time.perf_counter()
        step = analyse_step(depth, np.moveaxis(np.asarray(sceneflow), -1, 0), k, fps=self.fps,
                            settings=self.settings)
        self.seconds += time.perf_counter() - start
        cam = step.camera
        pred = score_step(cam.rotation, cam.translation, cam.moving, step.labels,
                          {r.label: r.speed for r in step.regions}, reliable=cam.reliable, **truth)
        base = score_static_baseline(depth.shape, **truth)
        bg_residual = np.linalg.norm(ref.residual[:, background], axis=0) if background.any() else np.zeros(0)
        row = {"key": key, "reliable": cam.reliable, "reason": cam.reason,
               "reference": {"reliable": ref.reliable, "reason": ref.reason,
                             "background_pixels": int(background.sum()),
                             "background_residual_median_m": (float(np.median(bg_residual))
                                                              if bg_residual.size else None),
                             "step_m": float(np.linalg.norm(ref.translation))},
               "prediction": self._scores(pred, cam.translation, ref.translation),
               "static_baseline": self._scores(base, np.zeros(3), ref.translation)}
        self.rows.append(row)
        return row

    @staticmethod
    def _scores(s: StepScores, t_pred, t_gt) -> dict:
        m = s.mask
        return {"step_m": float(np.linalg.norm(t_pred)),
                "translation_m": s.camera.translation, "translation_relative": s.camera.translation_relative,
                "translation_direction_deg": _translation_direction_deg(np.asarray(t_pred), np.asarray(t_gt)),
                "rotation_deg": s.camera.rotation,
                "mask": {"tp": m.true_positives, "fp": m.false_positives, "fn": m.false_negatives,
                         "iou": m.iou, "f1": m.f1},
                "speed": {"mean_error_mps": s.speed.mean_error, "matched": s.speed.matched,
                          "objects": [{"object_id": o.object_id, "gt_mps": o.gt_speed,
                                       "pred_mps": o.pred_speed, "error_mps": o.error}
                                      for o in s.speed.objects]}}

    def _pooled(self, which: str) -> dict:
        rows = [r[which] for r in self.rows]
        tp, fp, fn = (sum(r["mask"][c] for r in rows) for c in ("tp", "fp", "fn"))
        errors = [o["error_mps"] for r in rows for o in r["speed"]["objects"]]
        return {
            "step_m": _nanmean(r["step_m"] for r in rows),
            "translation_m": _nanmean(r["translation_m"] for r in rows),
            "translation_m_median": _nanmedian(r["translation_m"] for r in rows),
            "translation_relative": _nanmean(r["translation_relative"] for r in rows),
            "translation_direction_deg": _nanmean(r["translation_direction_deg"] for r in rows),
            "rotation_deg": _nanmean(r["rotation_deg"] for r in rows),
            "mask_iou": tp / (tp + fp + fn) if tp + fp + fn else None,
            "mask_f1": 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else None,
            "speed_error_mps": _nanmean(errors),
            "objects": len(errors),
            "objects_matched": sum(r["speed"]["matched"] for r in rows),
        }

    def summary(self) -> dict:
        units = "m, m/s"
        if self.up_to_scale:
            units = ("the model's unit (up to scale: translations, translation errors and speeds are not in "
                     "metres; rotation, direction and mask scores are unit-free)")
        return {
            "reference": REFERENCE_NOTE,
            "fps": self.fps,
            "units": units,
            "settings": dataclasses.asdict(self.settings),
            "num_images": len(self.rows),
            "unreliable": sum(not r["reliable"] for r in self.rows),
            "reference_unreliable": sum(not r["reference"]["reliable"] for r in self.rows),
            "seconds_per_image": self.seconds / len(self.rows) if self.rows else None,
            "prediction": _finite(self._pooled("prediction")),
            "static_baseline": _finite(self._pooled("static_baseline")),
            "per_image": _finite(self.rows),
        }
