"""Camera motion and object motion from one time step of predicted depth and scene flow.

Conventions (those of ``SceneFlowOutput``): ``X`` (3, H, W) is the point seen at each pixel of frame t
in the camera coordinates of frame t (x right, y down, z forward, metres; ``backproject_depth``);
the forward scene flow ``F`` takes it to its position at t+1 *in the camera coordinates of frame t+1*
(what the network predicts and what projects into image t+1). A static point therefore satisfies

    X + F = R X + t,        (R, t) = T_{cam(t+1) <- cam(t)},

i.e. ``(R, t)`` maps frame-t camera coordinates into frame-t+1 camera coordinates: the motion of the
static world as the camera sees it. The camera's own motion (its pose change, the pose of camera t+1
in the coordinates of camera t, as KITTI odometry poses) is the inverse ``[R^T | -R^T t]``: driving
forward gives t ~ (0, 0, -d) and a pose change of (0, 0, +d). ``CameraMotion.pose_change`` returns it.

The object's own motion at a pixel is what is left once the camera-induced part is removed, brought
back into frame t's axes (a world frame fixed to camera t): ``residual = R^T (X + F - t) - X``; it is
zero on static points, and its norm does not depend on the frame chosen.

Fit: a weighted rigid least-squares fit (Kabsch/Umeyama without scale) inside a robust loop. RANSAC
on minimal 3-point sets (seeded, so the result is deterministic) scores hypotheses by the truncated
quadratic cost (MSAC); the best one starts an IRLS refinement with Tukey weights on ``r / tau(Z)``.
A pixel is static when its residual is below ``tau(Z) = tau_0 + tau_rel * Z``: a threshold that grows
with depth because the error of monocular depth and of the scene flow derived from it grows with
distance (a disparity error of a fraction of a pixel is a depth error growing like Z^2; a linear
threshold keeps the far background static while a car 30 m away moving 0.35 m per frame still
stands out). The same ``tau(Z)`` weights the fit (``1 / tau^2``: far points, less certain, count
less). A step where too few pixels follow one rigid motion (a frame filled by moving objects, or
almost no valid depth) is returned with ``reliable=False`` and the reason, never raised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import cv2
import numpy as np

from mmsf.geometry import DEPTH_MAX, DEPTH_MIN, KITTI_BASELINE

KITTI_FPS = 10.0  # KITTI raw's frame rate (Hz)


@dataclass(frozen=True)
class MotionSettings:
    """Parameters of the camera-motion fit and the moving-region extraction (all have defaults)."""

    static_threshold: float = 0.05  # tau_0 (m): static residual limit at zero depth
    static_threshold_per_metre: float = 0.01  # tau_rel: its growth per metre of depth
    min_depth: float = 1.0  # m; nearer pixels (clamped or degenerate depth) take no part
    max_depth: float = 75.0  # m; below the 80 m clamp, so clamped sky never counts as a surface
    ransac_iterations: int = 256  # 0: no RANSAC, start from the weighted fit of all valid pixels
    refine_iterations: int = 20  # IRLS steps; 0 with ransac_iterations 0 = plain least squares
    max_fit_points: int = 20000  # valid pixels used by the fit (seeded subsample); all are classified
    ransac_score_points: int = 2000  # of those, the ones that score the RANSAC hypotheses (IRLS uses all)
    min_static_pixels: int = 100  # fewer static pixels: the step is unreliable
    min_static_fraction: float = 0.2  # of the valid pixels
    opening_size: int = 3  # px; square kernel of the morphological opening of the moving mask
    min_region_pixels: int = 30  # moving regions smaller than this (after the opening) are dropped
    seed: int = 0

    def __post_init__(self) -> None:
        positive = ("static_threshold", "min_depth", "max_depth", "max_fit_points", "ransac_score_points",
                    "opening_size")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in positive and not value > 0:
                raise ValueError(f"MotionSettings.{f.name} must be positive, got {value}")
            if isinstance(value, (int, float)) and value < 0:
                raise ValueError(f"MotionSettings.{f.name} must be >= 0, got {value}")
        if self.max_depth <= self.min_depth:
            raise ValueError(f"MotionSettings.max_depth ({self.max_depth}) must exceed min_depth "
                             f"({self.min_depth})")
        if not 0 <= self.min_static_fraction <= 1:
            raise ValueError(f"MotionSettings.min_static_fraction must be in [0, 1], got "
                             f"{self.min_static_fraction}")


@dataclass(frozen=True, eq=False)
class CameraMotion:
    """One time step t -> t+1. ``rotation`` (3, 3) and ``translation`` (3,) map frame-t camera
    coordinates to frame-t+1 ones (static points: X + F = R X + t); maps are (H, W) unless noted."""

    rotation: np.ndarray
    translation: np.ndarray
    valid: np.ndarray  # bool: finite depth within [min_depth, max_depth] and finite scene flow
    static: np.ndarray  # bool: valid and residual < threshold
    moving: np.ndarray  # bool: valid and residual >= threshold
    residual: np.ndarray  # (3, H, W) float32 object motion (m per frame, frame-t axes); 0 where invalid
    threshold: np.ndarray  # float32 tau(Z) (m)
    num_valid: int
    num_static: int
    reliable: bool
    reason: str  # why the step is unreliable; "" when reliable

    @property
    def scene_motion(self) -> np.ndarray:
        """(4, 4) ``T_{cam(t+1) <- cam(t)}`` = [R | t]."""
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = self.rotation, self.translation
        return out

    @property
    def pose_change(self) -> np.ndarray:
        """(4, 4) the camera's own motion ``T_{cam(t) <- cam(t+1)}`` = [R^T | -R^T t]: camera t+1's pose
        in camera t's coordinates (its translation is where the camera went, in metres)."""
        out = np.eye(4)
        out[:3, :3] = self.rotation.T
        out[:3, 3] = -self.rotation.T @ self.translation
        return out

    def camera_speed(self, fps: float = KITTI_FPS) -> float:
        """m/s of the camera."""
        return float(np.linalg.norm(self.translation)) * check_fps(fps)


@dataclass(frozen=True, eq=False)
class MovingRegion:
    """A connected moving region of one time step (after the opening and the minimum area)."""

    label: int  # its value in ``FrameMotion.labels`` (1..n)
    pixels: int
    bbox: tuple[int, int, int, int]  # x, y, width, height (px)
    centroid: tuple[float, float]  # x, y (px)
    mean_position: np.ndarray  # (3,) m, frame-t camera coordinates
    mean_residual: np.ndarray  # (3,) m per frame, object motion in frame-t axes
    speed: float  # m/s: |mean_residual| * fps


@dataclass(frozen=True, eq=False)
class FrameMotion:
    """Everything ``analyse_step`` finds for one time step."""

    camera: CameraMotion
    labels: np.ndarray  # (H, W) int32: 0 background, region labels 1..n
    regions: tuple[MovingRegion, ...]
    fps: float

    def as_arrays(self) -> dict[str, np.ndarray]:
        """Flat arrays of the step for a file writer: per step ``rotation`` (3, 3), ``translation`` (3,),
        ``pose_change`` (4, 4), ``reliable`` (), ``moving`` (H, W) bool, ``residual`` (3, H, W) float32,
        ``labels`` (H, W) int32; per region (n rows, in label order 1..n) ``region_pixels`` (n,),
        ``region_bbox`` (n, 4) x y w h, ``region_mean_position`` (n, 3), ``region_mean_residual``
        (n, 3), ``region_speed`` (n,) m/s. The reason of an unreliable step is ``camera.reason``."""
        n = len(self.regions)
        return {
            "rotation": self.camera.rotation, "translation": self.camera.translation,
            "pose_change": self.camera.pose_change, "reliable": np.array(self.camera.reliable),
            "moving": self.camera.moving, "residual": self.camera.residual, "labels": self.labels,
            "region_pixels": np.array([r.pixels for r in self.regions], np.int64).reshape(n),
            "region_bbox": np.array([r.bbox for r in self.regions], np.int64).reshape(n, 4),
            "region_mean_position": np.array([r.mean_position for r in self.regions]).reshape(n, 3),
            "region_mean_residual": np.array([r.mean_residual for r in self.regions]).reshape(n, 3),
            "region_speed": np.array([r.speed for r in self.regions]).reshape(n),
        }


def check_fps(fps: float) -> float:
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive frame rate in Hz, got {fps!r}")
    return float(fps)


def _array(x, name: str, ndim: int) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor
        x = x.detach().cpu().numpy()
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimensions, got shape {x.shape}")
    return x


# ------------------------------------------------------------------------------------- geometry
def depth_from_disparity(disparity, *, fx: float, width: int, baseline: float = KITTI_BASELINE
                         ) -> np.ndarray:
    """Depth (H, W) m from the network's disparity (H, W) (a fraction of the image width), clamped to
    [DEPTH_MIN, DEPTH_MAX] as ``mmsf.geometry.disp_to_depth``."""
    disp_px = _array(disparity, "disparity", 2) * width
    with np.errstate(divide="ignore"):
        depth = fx * baseline / disp_px
    return np.clip(np.where(disp_px > 0, depth, DEPTH_MAX), DEPTH_MIN, DEPTH_MAX)


def backproject_depth(depth, k) -> np.ndarray:
    """(3, H, W) camera-frame points of a depth map (H, W); pixel centres at integer coordinates."""
    depth, k = _array(depth, "depth", 2), _array(k, "k", 2)
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x = (u - k[0, 2]) / k[0, 0]
    y = (v - k[1, 2]) / k[1, 1]
    return np.stack([x * depth, y * depth, depth])


def rigid_fit(p: np.ndarray, q: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted rigid fit (Kabsch, no scale): R, t minimising sum w |R p + t - q|^2.

    p, q: (..., N, 3); w: (..., N) >= 0 (None: equal). Returns R (..., 3, 3) (a proper rotation) and
    t (..., 3). Batched over the leading dimensions.
    """
    if w is None:
        w = np.ones(p.shape[:-1])
    w = w / np.maximum(w.sum(-1, keepdims=True), 1e-300)
    mp = (w[..., None] * p).sum(-2)
    mq = (w[..., None] * q).sum(-2)
    if p.ndim == 2:  # one point set: a matrix product (einsum's generic loop is ~10x slower here)
        cov = (w[:, None] * (p - mp)).T @ (q - mq)
    else:
        cov = np.einsum("...n,...ni,...nj->...ij", w, p - mp[..., None, :], q - mq[..., None, :])
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    fix = np.ones(d.shape + (3,))
    fix[..., 2] = d
    r = np.swapaxes(vt, -1, -2) @ (fix[..., :, None] * np.swapaxes(u, -1, -2))
    return r, mq - (r @ mp[..., None])[..., 0]


def object_motion(points, sceneflow, rotation, translation) -> np.ndarray:
    """(3, H, W) object motion ``R^T (X + F - t) - X`` (m per frame, frame-t axes) of points X and
    forward scene flow F, both (3, H, W), given the camera motion (R, t) (frame t -> t+1 coordinates)."""
    x, f = np.asarray(points, np.float64), np.asarray(sceneflow, np.float64)
    r, t = np.asarray(rotation, np.float64), np.asarray(translation, np.float64)
    return np.einsum("ji,jhw->ihw", r, x + f - t[:, None, None]) - x


def _residual_norm(r: np.ndarray, t: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """|R p + t - q| (N,) of one motion (r (3, 3), t (3,)) on points p, q (N, 3)."""
    d = p @ r.T
    d += t - q
    return np.sqrt(np.einsum("ni,ni->n", d, d))


def _squared_residuals(r: np.ndarray, t: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """|R_b p + t_b - q|^2 (B, N) of B rigid motions (r (B, 3, 3) proper rotations, t (B, 3)) on points
    p, q (N, 3), as one (N, 17) x (17, B) matrix product. Since |R p| = |p|, the square expands to
    |p|^2 + |q|^2 + |t|^2 - 2 t.q + 2 p.(R^T t) - 2 sum_ij R_ij q_i p_j: the terms of the points form
    17 columns, those of the motions 17 rows. The RANSAC's scoring of 256 motions on 2000 points took
    2 ms per frame this way against 44 ms for the (N, B, 3) residuals; in float64 the cancellation
    costs at most about 2e-11 m^2 for points up to 75 m away, against a threshold^2 of >= 2.5e-3 m^2."""
    n, b = len(p), len(r)
    points = np.empty((n, 17))
    points[:, 0] = np.einsum("ni,ni->n", p, p) + np.einsum("ni,ni->n", q, q)
    points[:, 1] = 1.0
    points[:, 2:5] = p
    points[:, 5:8] = q
    points[:, 8:] = (q[:, :, None] * p[:, None, :]).reshape(n, 9)
    motions = np.empty((17, b))
    motions[0] = 1.0
    motions[1] = np.einsum("bi,bi->b", t, t)
    motions[2:5] = 2.0 * np.einsum("bji,bj->ib", r, t)
    motions[5:8] = -2.0 * t.T
    motions[8:] = -2.0 * r.reshape(b, 9).T
    return np.maximum(points @ motions, 0.0).T


# ------------------------------------------------------------------------------------- the fit
def _ransac(p, q, tau, settings: MotionSettings, rng) -> tuple[np.ndarray, np.ndarray]:
    """Best MSAC hypothesis of ``settings.ransac_iterations`` minimal 3-point fits, scored on a seeded
    subset of ``settings.ransac_score_points`` points: scoring dominates the cost, a few thousand points
    rank hypotheses as well as all of them, and the IRLS that follows uses every fit point. All
    hypotheses are fitted and scored at once; ties go to the first drawn."""
    n = len(p)
    samples = rng.integers(0, n, size=(settings.ransac_iterations, 3))
    score = np.arange(n) if n <= settings.ransac_score_points else np.sort(
        rng.choice(n, settings.ransac_score_points, replace=False))
    p_score, q_score, tau2 = p[score], q[score], tau[score] ** 2
    ps, qs = p[samples], q[samples]
    area = np.linalg.norm(np.cross(ps[:, 1] - ps[:, 0], ps[:, 2] - ps[:, 0]), axis=-1)
    keep = area > 1e-2  # m^2 (twice the triangle area): nearly collinear samples fix no rotation
    if not keep.any():
        return np.eye(3), np.zeros(3)
    r, t = rigid_fit(ps[keep], qs[keep])
    cost = np.minimum(_squared_residuals(r, t, p_score, q_score) / tau2, 1.0).sum(-1)
    i = int(np.argmin(cost))
    return r[i], t[i]


def _refine(p, q, tau, r, t, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """IRLS with Tukey weights on r / tau (cut-off at the static threshold) and 1 / tau^2 scaling."""
    for _ in range(iterations):
        z = _residual_norm(r, t, p, q) / tau
        w = np.where(z < 1.0, (1.0 - z**2) ** 2, 0.0) / tau**2
        if np.count_nonzero(w) < 3:
            break
        r_new, t_new = rigid_fit(p, q, w)
        step = np.abs(r_new - r).max() + np.abs(t_new - t).max()
        r, t = r_new, t_new
        if step < 1e-10:
            break
    return r, t


def fit_camera_motion(points, sceneflow, *, settings: MotionSettings = MotionSettings(),
                      valid=None) -> CameraMotion:
    """Camera motion of one step from points ``X`` (3, H, W) (m, frame-t camera) and forward scene
    flow ``F`` (3, H, W) (m); ``valid`` (H, W) bool restricts the pixels further (e.g. a GT mask)."""
    x, f = _array(points, "points", 3), _array(sceneflow, "sceneflow", 3)
    if x.shape[0] != 3 or f.shape != x.shape:
        raise ValueError(f"points and sceneflow must both be (3, H, W), got {x.shape} and {f.shape}")
    h, w = x.shape[1:]
    depth = x[2]
    ok = np.isfinite(x).all(0) & np.isfinite(f).all(0)
    ok &= (depth >= settings.min_depth) & (depth <= settings.max_depth)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != (h, w):
            raise ValueError(f"valid: expected an ({h}, {w}) mask, got shape {valid.shape}")
        ok &= valid
    tau_map = settings.static_threshold + settings.static_threshold_per_metre * np.where(ok, depth, 0.0)
    idx = np.flatnonzero(ok)
    n_valid = idx.size
    rng = np.random.default_rng(settings.seed)
    if n_valid < max(settings.min_static_pixels, 3):
        return _result(np.eye(3), np.zeros(3), x, f, ok, tau_map,
                       f"too few valid pixels: {n_valid} of {h * w} have finite depth within "
                       f"[{settings.min_depth}, {settings.max_depth}] m", settings)
    fit_idx = idx if n_valid <= settings.max_fit_points else np.sort(
        rng.choice(idx, settings.max_fit_points, replace=False))
    p = x.reshape(3, -1)[:, fit_idx].T
    q = p + f.reshape(3, -1)[:, fit_idx].T
    tau = tau_map.ravel()[fit_idx]
    if settings.ransac_iterations > 0:
        r, t = _ransac(p, q, tau, settings, rng)
    else:  # the "whole world is static" fit: every valid pixel, weights 1 / tau^2
        r, t = rigid_fit(p, q, 1.0 / tau**2)
    r, t = _refine(p, q, tau, r, t, settings.refine_iterations)
    return _result(r, t, x, f, ok, tau_map, None, settings)


def _result(r, t, x, f, ok, tau_map, reason: str | None, settings: MotionSettings) -> CameraMotion:
    """Residuals, masks and the reliability verdict of a fitted (or failed) step."""
    residual = np.where(ok[None], object_motion(np.where(ok[None], x, 0.0), np.where(ok[None], f, 0.0), r, t),
                        0.0)
    norm = np.linalg.norm(residual, axis=0)
    static = ok & (norm < tau_map) if reason is None else np.zeros_like(ok)
    moving = ok & ~static if reason is None else np.zeros_like(ok)
    n_valid, n_static = int(ok.sum()), int(static.sum())
    if reason is None:
        need = max(settings.min_static_pixels, math.ceil(settings.min_static_fraction * n_valid))
        if n_static < need:
            reason = (f"too few static pixels: {n_static} of {n_valid} valid "
                      f"({100.0 * n_static / n_valid:.1f} %) follow one rigid motion; at least {need} needed")
        else:
            spread = np.linalg.eigvalsh(np.cov(x.reshape(3, -1)[:, static.ravel()]))
            if spread[1] < 1e-2:  # m^2: static points on a line leave the rotation about it free
                reason = "the static pixels lie nearly on a line: the rotation is not determined"
    return CameraMotion(rotation=r, translation=t, valid=ok, static=static, moving=moving,
                        residual=residual.astype(np.float32), threshold=tau_map.astype(np.float32),
                        num_valid=n_valid, num_static=n_static, reliable=not reason, reason=reason or "")


# ------------------------------------------------------------------------------ moving regions
def _motion_seams(camera: CameraMotion) -> np.ndarray:
    """(H, W) bool: moving pixels whose object motion differs from a moving 4-neighbour's by more than
    the static threshold. Two objects that touch in the image (a car behind another) but move
    differently are thus cut apart by a 2-pixel seam instead of merging into one region."""
    res, moving, tau = camera.residual, camera.moving, camera.threshold
    seam = np.zeros_like(moving)
    for axis in (1, 2):  # vertical, horizontal neighbours
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        jump = np.linalg.norm(res[tuple(a)] - res[tuple(b)], axis=0)
        both = moving[tuple(a[1:])] & moving[tuple(b[1:])]
        cut = both & (jump > np.minimum(tau[tuple(a[1:])], tau[tuple(b[1:])]))
        seam[tuple(a[1:])] |= cut
        seam[tuple(b[1:])] |= cut
    return seam


def moving_regions(camera: CameraMotion, points, *, fps: float = KITTI_FPS,
                   settings: MotionSettings = MotionSettings()
                   ) -> tuple[np.ndarray, tuple[MovingRegion, ...]]:
    """Connected moving regions: the moving mask opened with a ``opening_size`` square (speckle and
    one-pixel bridges go), cut where the object motion jumps (``_motion_seams``), 8-connected
    components of at least ``min_region_pixels``. Returns the label
    map (H, W) int32 (0 = none) and the regions, largest first, relabelled 1..n in that order."""
    fps = check_fps(fps)
    x = _array(points, "points", 3)
    kernel = np.ones((settings.opening_size, settings.opening_size), np.uint8)
    mask = cv2.morphologyEx(camera.moving.astype(np.uint8), cv2.MORPH_OPEN, kernel).astype(bool)
    mask &= camera.moving & ~_motion_seams(camera)
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = [i for i in range(1, count) if stats[i, cv2.CC_STAT_AREA] >= settings.min_region_pixels]
    keep.sort(key=lambda i: (-stats[i, cv2.CC_STAT_AREA], i))
    out = np.zeros(labels.shape, np.int32)
    regions = []
    for new, i in enumerate(keep, start=1):
        sel = labels == i
        out[sel] = new
        mean_residual = camera.residual[:, sel].astype(np.float64).mean(1)
        regions.append(MovingRegion(
            label=new, pixels=int(stats[i, cv2.CC_STAT_AREA]),
            bbox=tuple(int(v) for v in stats[i, :4]),
            centroid=(float(centroids[i, 0]), float(centroids[i, 1])),
            mean_position=x[:, sel].mean(1), mean_residual=mean_residual,
            speed=float(np.linalg.norm(mean_residual)) * fps))
    return out, tuple(regions)


def analyse_step(depth, sceneflow, k, *, fps: float = KITTI_FPS,
                 settings: MotionSettings = MotionSettings(), valid=None) -> FrameMotion:
    """Camera motion, moving mask and moving regions of one time step from depth (H, W) m, forward
    scene flow (3, H, W) m and intrinsics k (3, 3) (numpy or torch)."""
    fps = check_fps(fps)
    points = backproject_depth(depth, k)
    camera = fit_camera_motion(points, sceneflow, settings=settings, valid=valid)
    labels, regions = moving_regions(camera, points, fps=fps, settings=settings)
    return FrameMotion(camera=camera, labels=labels, regions=regions, fps=fps)
