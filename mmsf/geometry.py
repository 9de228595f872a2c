"""Camera geometry shared by the data pipeline, the network, the losses and the metric.

Conventions (those of the released Multi-Mono-SF code: utils/sceneflow_util.py and augmentations.py):

* pixel grid: u in 0..W-1 (x, columns), v in 0..H-1 (y, rows);
* intrinsics K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] valid at one image size;
* disparity d in pixels, depth = fx * baseline / (d + 1e-4), clamped to [1e-3, 80] m;
* scene flow is a metric 3D displacement in the camera frame of the reference time;
* horizontal flip: cx' = W - cx (the released code uses no "-1"), scene flow x negated.

Intrinsics helpers accept numpy arrays ``(3, 3)`` or torch tensors ``(..., 3, 3)`` and return a
new object of the same kind. Everything else is batched torch.
"""

from __future__ import annotations

import numpy as np
import torch

KITTI_BASELINE = 0.54
DEPTH_MIN = 1e-3
DEPTH_MAX = 80.0
DISP_EPS = 1e-4
PROJ_EPS = 1e-8


def _copy(K):
    if isinstance(K, torch.Tensor):
        return K.clone()
    return np.array(K, dtype=np.float64, copy=True)


def _check_k(K) -> None:
    if tuple(K.shape[-2:]) != (3, 3):
        raise ValueError(f"intrinsics must have shape (..., 3, 3), got {tuple(K.shape)}")


def crop_intrinsics(K, x0: float, y0: float):
    """Intrinsics after cropping a window whose top-left corner is (x0, y0)."""
    _check_k(K)
    K = _copy(K)
    K[..., 0, 2] -= x0
    K[..., 1, 2] -= y0
    return K


def scale_intrinsics(K, sx: float, sy: float):
    """Intrinsics after resizing by (sx, sy): fx, cx scale with sx and fy, cy with sy.

    Plain multiplication, as in the released code (not the half-pixel-centre convention).
    """
    _check_k(K)
    K = _copy(K)
    K[..., 0, 0] *= sx
    K[..., 0, 2] *= sx
    K[..., 1, 1] *= sy
    K[..., 1, 2] *= sy
    return K


def resize_intrinsics(K, src_hw: tuple[int, int], dst_hw: tuple[int, int]):
    """Intrinsics valid at ``src_hw`` = (H, W) rescaled to ``dst_hw``."""
    return scale_intrinsics(K, dst_hw[1] / src_hw[1], dst_hw[0] / src_hw[0])


def flip_intrinsics(K, width: float):
    """Intrinsics of the horizontally flipped image: cx' = width - cx (released convention)."""
    _check_k(K)
    K = _copy(K)
    K[..., 0, 2] = width - K[..., 0, 2]
    return K


def _as_b111(x, ref: torch.Tensor) -> torch.Tensor:
    """A per-sample scalar (float, (B,) or (B,1,1,1)) broadcastable against (B, C, H, W)."""
    t = torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
    if t.ndim == 0:
        return t
    return t.reshape(-1, *([1] * (ref.ndim - 1)))


def disp_to_depth(disp_px: torch.Tensor, fx, baseline=KITTI_BASELINE, clamp: bool = True) -> torch.Tensor:
    """Depth (m) from disparity in pixels, ``(B, 1, H, W)``; fx and baseline: float or ``(B,)``."""
    depth = _as_b111(fx, disp_px) * _as_b111(baseline, disp_px) / (disp_px + DISP_EPS)
    return depth.clamp(DEPTH_MIN, DEPTH_MAX) if clamp else depth


def depth_to_disp(depth: torch.Tensor, fx, baseline=KITTI_BASELINE) -> torch.Tensor:
    """Disparity in pixels from depth (m); exact inverse of ``disp_to_depth`` without clamp/eps."""
    return _as_b111(fx, depth) * _as_b111(baseline, depth) / depth


def normalized_to_pixels(disp_norm: torch.Tensor, width: int) -> torch.Tensor:
    """Disparity as a fraction of the image width (network output) to pixels at that width."""
    return disp_norm * width


_GRID_CACHE: dict[tuple, torch.Tensor] = {}


def pixel_grid(h: int, w: int, *, device=None, dtype=torch.float32) -> torch.Tensor:
    """Pixel coordinates ``(1, 2, H, W)``: channel 0 = u (column), channel 1 = v (row). Cached."""
    key = (h, w, str(device), dtype)
    grid = _GRID_CACHE.get(key)
    if grid is None:
        v, u = torch.meshgrid(
            torch.arange(h, device=device, dtype=dtype),
            torch.arange(w, device=device, dtype=dtype),
            indexing="ij",
        )
        grid = torch.stack([u, v])[None]
        if len(_GRID_CACHE) > 64:
            _GRID_CACHE.clear()
        _GRID_CACHE[key] = grid
    return grid


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """3D points ``(B, 3, H, W)`` = depth * K^-1 [u, v, 1] from depth ``(B, 1, H, W)``, K ``(B, 3, 3)``."""
    if depth.ndim != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be (B, 1, H, W), got {tuple(depth.shape)}")
    _check_k(K)
    b, _, h, w = depth.shape
    grid = pixel_grid(h, w, device=depth.device, dtype=depth.dtype)
    ones = torch.ones_like(grid[:, :1])
    pix = torch.cat([grid, ones], 1).reshape(1, 3, h * w)
    # Inverse in float64 for accuracy (cheap: 3x3 per sample).
    k_inv = torch.linalg.inv(K.double()).to(depth.dtype)
    rays = torch.matmul(k_inv, pix).reshape(b, 3, h, w)
    return rays * depth


def project(points: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pixel coordinates ``(B, 2, H, W)`` of camera points ``(B, 3, H, W)``: (KP)_xy / ((KP)_z + 1e-8)."""
    if points.ndim != 4 or points.shape[1] != 3:
        raise ValueError(f"points must be (B, 3, H, W), got {tuple(points.shape)}")
    _check_k(K)
    b, _, h, w = points.shape
    proj = torch.matmul(K.to(points.dtype), points.reshape(b, 3, h * w)).reshape(b, 3, h, w)
    return proj[:, :2] / (proj[:, 2:3] + PROJ_EPS)


def sceneflow_to_flow(sf: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Optical flow ``(B, 2, H, W)`` induced by scene flow ``(B, 3, H, W)`` at points of ``depth``."""
    points = backproject(depth, K)
    coords = project(points + sf, K)
    h, w = depth.shape[-2:]
    return coords - pixel_grid(h, w, device=depth.device, dtype=depth.dtype)


def disparity_next(disp_px: torch.Tensor, sf_z: torch.Tensor, fx, baseline=KITTI_BASELINE) -> torch.Tensor:
    """Disparity at t+1 in frame-t coordinates (the D2 rule of the released evaluation).

    depth_t = clamp(fx*b/(d+1e-4), 1e-3, 80); d_{t+1} = fx*b / (depth_t + sf_z), no clamp afterwards.
    """
    depth = disp_to_depth(disp_px, fx, baseline, clamp=True)
    return _as_b111(fx, disp_px) * _as_b111(baseline, disp_px) / (depth + sf_z)


def flip_image(x: torch.Tensor) -> torch.Tensor:
    """Horizontal flip of any ``(..., H, W)`` tensor."""
    return torch.flip(x, dims=[-1])


def flip_sceneflow(sf: torch.Tensor) -> torch.Tensor:
    """Horizontal flip of scene flow ``(..., 3, H, W)``: mirror the map and negate x."""
    if sf.shape[-3] != 3:
        raise ValueError(f"scene flow must be (..., 3, H, W), got {tuple(sf.shape)}")
    flipped = torch.flip(sf, dims=[-1])
    sign = torch.tensor([-1.0, 1.0, 1.0], dtype=sf.dtype, device=sf.device).reshape(3, 1, 1)
    return flipped * sign
