"""Colour codings: disparity, optical flow (Middlebury colour wheel) and 3D scene flow (CIE-LAB).

All functions take numpy arrays and return uint8 RGB images ``(H, W, 3)``.

* Disparity: the KITTI devkit's false-colour map (black-blue-magenta-red-yellow-white ramp over
  ``[0, max_disp]``).
* Optical flow: the Middlebury colour wheel of Baker et al. (55 hues: RY 15, YG 6, GC 4, CB 11,
  BM 13, MR 6). Convention: **+x (rightwards) is red, +y (downwards, image rows) is yellow/orange,
  -x is cyan/blue, -y is blue/violet**; saturation grows with magnitude relative to ``max_flow``
  (zero flow is white, vectors beyond ``max_flow`` are darkened by 0.75).
* Scene flow: the paper colour-codes 3D scene flow in the CIE-LAB space (supplementary,
  "Scene Flow Color Coding": a sphere of vectors mapped into LAB). The paper shows only the figure,
  so the exact axis assignment here is ours: the vector is divided by ``max_magnitude`` (radius
  clipped to 1) and mapped to ``a* = 100 x`` (right = red, left = green), ``b* = 100 z``
  (forwards = yellow, backwards = blue) and ``L* = 50 - 40 y`` (up = lighter, down = darker, camera
  y points down). The zero vector is the centre colour L*=50, a*=b*=0 (a mid grey); out-of-gamut
  colours are clipped to sRGB.
"""

from __future__ import annotations

import cv2
import numpy as np

# KITTI devkit disparity colour map: (r, g, b, relative bin width)
_DISP_MAP = np.array(
    [
        [0, 0, 0, 114],
        [0, 0, 1, 185],
        [1, 0, 0, 114],
        [1, 0, 1, 174],
        [0, 1, 0, 114],
        [0, 1, 1, 185],
        [1, 1, 0, 114],
        [1, 1, 1, 0],
    ],
    dtype=np.float64,
)
SCENEFLOW_L_CENTRE = 50.0
_LAB_AB_SCALE = 100.0
_LAB_L_SCALE = 40.0


def disparity_to_color(
    disparity: np.ndarray, *, max_disp: float | None = None, valid: np.ndarray | None = None
) -> np.ndarray:
    """Disparity ``(H, W)`` px to RGB ``(H, W, 3)`` uint8; ``max_disp`` defaults to the valid maximum.
    Invalid pixels (``valid`` False or non-finite) are black."""
    if disparity.ndim != 2:
        raise ValueError(f"disparity: expected (H, W), got {disparity.shape}")
    disparity = disparity.astype(np.float64)
    ok = np.isfinite(disparity) if valid is None else (valid & np.isfinite(disparity))
    if max_disp is None:
        max_disp = float(disparity[ok].max()) if ok.any() else 1.0
    max_disp = max(float(max_disp), 1e-6)
    val = np.clip(np.where(ok, disparity, 0.0) / max_disp, 0.0, 1.0)
    weights = _DISP_MAP[:-1, 3] / _DISP_MAP[:, 3].sum()
    edges = np.concatenate([[0.0], np.cumsum(weights)])
    # bin i with edges[i] <= val < edges[i+1]; val == 1 falls in the last bin
    idx = np.clip(np.searchsorted(edges, val, side="right") - 1, 0, len(weights) - 1)
    w = 1.0 - (val - edges[idx]) / weights[idx]
    rgb = w[..., None] * _DISP_MAP[idx, :3] + (1.0 - w[..., None]) * _DISP_MAP[idx + 1, :3]
    rgb[~ok] = 0.0
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)


def _color_wheel() -> np.ndarray:
    """The Middlebury wheel ``(55, 3)`` float in [0, 255], starting at red and going towards yellow."""
    segments = [
        (15, (255, 0, 0), (255, 255, 0)),
        (6, (255, 255, 0), (0, 255, 0)),
        (4, (0, 255, 0), (0, 255, 255)),
        (11, (0, 255, 255), (0, 0, 255)),
        (13, (0, 0, 255), (255, 0, 255)),
        (6, (255, 0, 255), (255, 0, 0)),
    ]
    rows = []
    for count, start, end in segments:
        t = np.arange(count)[:, None] / count
        rows.append(np.array(start) * (1 - t) + np.array(end) * t)
    return np.floor(np.concatenate(rows)).astype(np.float64)


_WHEEL = _color_wheel()


def flow_to_color(
    flow: np.ndarray, *, max_flow: float | None = None, valid: np.ndarray | None = None
) -> np.ndarray:
    """Optical flow ``(H, W, 2)`` [u, v] px to RGB ``(H, W, 3)`` uint8 (Middlebury wheel).

    ``max_flow`` (px) defaults to the largest valid magnitude; invalid pixels are black."""
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow: expected (H, W, 2), got {flow.shape}")
    u, v = flow[..., 0].astype(np.float64), flow[..., 1].astype(np.float64)
    ok = np.isfinite(u) & np.isfinite(v)
    if valid is not None:
        ok &= valid
    u, v = np.where(ok, u, 0.0), np.where(ok, v, 0.0)
    mag = np.hypot(u, v)
    if max_flow is None:
        max_flow = float(mag[ok].max()) if ok.any() else 1.0
    rad = mag / max(float(max_flow), 1e-6)
    ncols = len(_WHEEL)
    # angle in (-1, 1]: +u maps to 1 (the wheel's end = red), +v to -0.5 (a quarter: yellow-orange)
    angle = np.arctan2(-v, -u) / np.pi
    fk = (angle + 1.0) / 2.0 * (ncols - 1)
    k0 = np.floor(fk).astype(np.int64)
    k1 = (k0 + 1) % ncols
    f = (fk - k0)[..., None]
    col = ((1 - f) * _WHEEL[k0 % ncols] + f * _WHEEL[k1]) / 255.0
    inside = (rad <= 1.0)[..., None]
    col = np.where(inside, 1.0 - rad[..., None] * (1.0 - col), col * 0.75)
    col[~ok] = 0.0
    return np.clip(np.floor(col * 255.0), 0, 255).astype(np.uint8)


def sceneflow_to_lab(sceneflow: np.ndarray, *, max_magnitude: float | None = None) -> np.ndarray:
    """Scene flow ``(H, W, 3)`` [x, y, z] m to CIE-LAB ``(H, W, 3)`` float32 (L* in [0, 100]).
    ``max_magnitude`` (m) defaults to the largest finite magnitude."""
    if sceneflow.ndim != 3 or sceneflow.shape[2] != 3:
        raise ValueError(f"sceneflow: expected (H, W, 3), got {sceneflow.shape}")
    sf = np.nan_to_num(sceneflow.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    mag = np.linalg.norm(sf, axis=-1)
    if max_magnitude is None:
        max_magnitude = float(mag.max()) if mag.size else 1.0
    unit = sf / max(float(max_magnitude), 1e-9)
    # keep the direction, clip the radius to the unit sphere
    scale = np.minimum(1.0, 1.0 / np.maximum(np.linalg.norm(unit, axis=-1), 1e-12))
    unit = unit * scale[..., None]
    lab = np.stack(
        [
            SCENEFLOW_L_CENTRE - _LAB_L_SCALE * unit[..., 1],
            _LAB_AB_SCALE * unit[..., 0],
            _LAB_AB_SCALE * unit[..., 2],
        ],
        axis=-1,
    )
    return lab.astype(np.float32)


def sceneflow_to_color(sceneflow: np.ndarray, *, max_magnitude: float | None = None) -> np.ndarray:
    """Scene flow ``(H, W, 3)`` m to RGB ``(H, W, 3)`` uint8 via the CIE-LAB coding above."""
    lab = sceneflow_to_lab(sceneflow, max_magnitude=max_magnitude)
    rgb = cv2.cvtColor(lab, cv2.COLOR_Lab2RGB)  # float32 LAB (L in 0..100) -> float RGB in [0, 1]
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
