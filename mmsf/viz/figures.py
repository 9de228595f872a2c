"""Error maps and side-by-side pictures, written as PNG with cv2 (RGB in, BGR on disk).

Error maps use the KITTI devkit's log colour scale: the normalised error
``min(err / 3 px, 20 * err / |gt|)`` (1.0 = exactly at the outlier threshold) is binned into ten
colours from dark blue (tiny) to dark red (>= 16x the threshold); pixels without GT are black and
pixels that are valid only in the ``occ`` GT (not ``noc``) are drawn at half brightness.
Unlike the devkit (which paints 3x3 blocks for visibility on the full-size image) each pixel is
coloured on its own, so the maps also read at the network's small resolutions.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mmsf.utils.io import atomic_write_bytes

# (lower, upper, r, g, b) of the devkit's log colour map
_LOG_COLORS = np.array(
    [
        [0, 0.0625, 49, 54, 149],
        [0.0625, 0.125, 69, 117, 180],
        [0.125, 0.25, 116, 173, 209],
        [0.25, 0.5, 171, 217, 233],
        [0.5, 1, 224, 243, 248],
        [1, 2, 254, 224, 144],
        [2, 4, 253, 174, 97],
        [4, 8, 244, 109, 67],
        [8, 16, 215, 48, 39],
        [16, 1e9, 165, 0, 38],
    ],
    dtype=np.float64,
)


def _log_error_colors(norm_err: np.ndarray, *, valid: np.ndarray, noc_valid: np.ndarray | None) -> np.ndarray:
    idx = np.clip(np.searchsorted(_LOG_COLORS[:, 1], norm_err, side="right"), 0, len(_LOG_COLORS) - 1)
    rgb = _LOG_COLORS[idx, 2:5]
    if noc_valid is not None:
        rgb = np.where((valid & ~noc_valid)[..., None], rgb * 0.5, rgb)
    rgb = np.where(valid[..., None], rgb, 0.0)
    return rgb.astype(np.uint8)


def disparity_error_map(
    *, estimate: np.ndarray, gt: np.ndarray, valid: np.ndarray, noc_valid: np.ndarray | None = None
) -> np.ndarray:
    """Disparity error picture. estimate, gt: (H, W) px; valid (occ), noc_valid: (H, W) bool
    -> (H, W, 3) uint8 RGB."""
    err = np.abs(estimate.astype(np.float64) - gt.astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        norm = np.minimum(err / 3.0, 20.0 * err / np.abs(gt.astype(np.float64)))
    return _log_error_colors(np.nan_to_num(norm, nan=0.0, posinf=1e9), valid=valid, noc_valid=noc_valid)


def flow_error_map(
    *, estimate: np.ndarray, gt: np.ndarray, valid: np.ndarray, noc_valid: np.ndarray | None = None
) -> np.ndarray:
    """Optical flow error picture. estimate, gt: (H, W, 2) px; valid, noc_valid: (H, W) bool."""
    err = np.linalg.norm(estimate.astype(np.float64) - gt.astype(np.float64), axis=-1)
    mag = np.linalg.norm(gt.astype(np.float64), axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        norm = np.minimum(err / 3.0, 20.0 * err / mag)
    return _log_error_colors(np.nan_to_num(norm, nan=0.0, posinf=1e9), valid=valid, noc_valid=noc_valid)


def to_uint8_image(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) float in [0, 1] or uint8 -> uint8 RGB; (3, H, W) is transposed first."""
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[0] == 3 and image.shape[2] != 3:
        image = np.transpose(image, (1, 2, 0))
    if image.dtype == np.uint8:
        return image
    return np.clip(np.round(image.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)


def _label(image: np.ndarray, text: str) -> np.ndarray:
    out = image.copy()
    scale = max(0.35, image.shape[0] / 400.0)
    org = (4, int(14 * scale) + 2)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def grid(panels: list[np.ndarray], *, labels: list[str] | None = None, columns: int = 2) -> np.ndarray:
    """Tile RGB uint8 panels (resized to the first panel's size) in a grid, optionally labelled."""
    if not panels:
        raise ValueError("grid: no panels")
    height, width = panels[0].shape[:2]
    tiles = []
    for i, panel in enumerate(panels):
        panel = to_uint8_image(panel)
        if panel.shape[:2] != (height, width):
            panel = cv2.resize(panel, (width, height), interpolation=cv2.INTER_NEAREST)
        tiles.append(_label(panel, labels[i]) if labels else panel)
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[r : r + columns], axis=1) for r in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)


def side_by_side(panels: list[np.ndarray], *, labels: list[str] | None = None) -> np.ndarray:
    """All panels in one row."""
    return grid(panels, labels=labels, columns=len(panels))


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write an RGB uint8 ``(H, W, 3)`` image (or float in [0, 1]) as PNG, atomically."""
    image = to_uint8_image(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{path}: expected an (H, W, 3) RGB image, got {image.shape}")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())
