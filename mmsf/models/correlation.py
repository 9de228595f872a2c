"""Cost volume with per-sample feature normalization (paper §3.1 "cost volume normalization", facts §1.3).

Pure torch. ``cost_volume`` loops over the (2r+1)^2 shifts of a zero-padded copy of ``feat2``: on CPU this
beat an ``unfold``-based volume by 4-14x (DESIGN.md) and it keeps memory at one product map at a time.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

NORM_EPS = 1e-16


def normalize_features(features: list[torch.Tensor]) -> list[torch.Tensor]:
    """Normalize each ``(B, C, H, W)`` map separately, per sample: ``(x - mean) / sqrt(var + 1e-16)``.

    Mean and (unbiased, torch's default) variance are taken over (C, H, W), as in UFlow and the released
    code. Statistics are computed in float32 so that bf16 autocast does not degrade them.
    """
    out = []
    for f in features:
        x = f.float()
        var, mean = torch.var_mean(x, dim=(1, 2, 3), keepdim=True)
        out.append(((x - mean) / torch.sqrt(var + NORM_EPS)).to(f.dtype))
    return out


def cost_volume(feat1: torch.Tensor, feat2: torch.Tensor, *, max_displacement: int = 4) -> torch.Tensor:
    """Correlation of ``feat1 (B, C, H, W)`` with ``feat2`` shifted by every (dy, dx) in [-r, r]^2.

    Returns ``(B, (2r+1)^2, H, W)`` where channel ``(dy + r) * (2r+1) + (dx + r)`` (dy outer, dx inner) holds
    ``mean_c feat1[c, y, x] * feat2[c, y + dy, x + dx]``, zero outside ``feat2``. This equals the FlowNet
    CUDA correlation with kernel 1 (which divides by k^2 C), so the two are interchangeable.
    """
    if feat1.shape != feat2.shape or feat1.ndim != 4:
        raise ValueError(f"cost_volume needs two equal (B, C, H, W) maps, got {tuple(feat1.shape)} "
                         f"and {tuple(feat2.shape)}")
    r = max_displacement
    _, _, h, w = feat1.shape
    padded = F.pad(feat2, (r, r, r, r))
    shifts = []
    for dy in range(2 * r + 1):
        rows = padded[:, :, dy:dy + h]
        for dx in range(2 * r + 1):
            shifts.append(torch.mean(feat1 * rows[..., dx:dx + w], dim=1))
    return torch.stack(shifts, dim=1)

