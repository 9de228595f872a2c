"""Bilinear sampling at pixel coordinates, as the released code samples (utils/sceneflow_util.py;
losses.py): zero padding and ``align_corners=True`` (pixel u maps to -1 + 2u/(W-1)). Used by the
self-supervised loss's warps and masks and by the in-the-wild pseudo disparity.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _normalized_grid(coords_px: torch.Tensor) -> torch.Tensor:
    """Pixel coordinates ``(B, 2, H, W)`` -> grid_sample grid ``(B, H, W, 2)`` in [-1, 1]."""
    h, w = coords_px.shape[-2:]
    gx = coords_px[:, 0] / max(w - 1, 1) * 2.0 - 1.0
    gy = coords_px[:, 1] / max(h - 1, 1) * 2.0 - 1.0
    return torch.stack([gx, gy], dim=-1)


def sample(values: torch.Tensor, coords_px: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``values`` ``(B, C, H, W)`` at pixel coordinates ``(B, 2, H, W)``; 0 outside."""
    if coords_px.shape[0] != values.shape[0] or coords_px.shape[1] != 2:
        raise ValueError(f"sample: coords must be (B, 2, H, W), got {tuple(coords_px.shape)}")
    return F.grid_sample(values, _normalized_grid(coords_px), mode="bilinear", padding_mode="zeros",
                         align_corners=True)
