"""Cost volume with per-sample feature normalization (paper §3.1 "cost volume normalization"; released
models/modules_sceneflow.py, compute_cost_volume and normalize_features).

Pure torch, two interchangeable implementations behind ``cost_volume`` (see its docstring).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mmsf.ops.precision import at_least_float32

NORM_EPS = 1e-16


def normalize_features(features: list[torch.Tensor]) -> list[torch.Tensor]:
    """Normalize each ``(B, C, H, W)`` map separately, per sample: ``(x - mean) / sqrt(var + 1e-16)``.

    Mean and (unbiased, torch's default) variance are taken over (C, H, W), as in UFlow and the released
    code. Statistics are computed in float32 so that bf16 autocast does not degrade them.

    The variance is the two-pass sum of squared deviations (as accurate as ``torch.var_mean``'s Welford
    update, equal to float32 rounding, and ~4x faster on CPU); the deviations are needed anyway.
    """
    out = []
    for f in features:
        x = at_least_float32(f)
        dims = (1, 2, 3)
        centered = x - x.mean(dim=dims, keepdim=True)
        var = centered.square().sum(dim=dims, keepdim=True) / (x[0].numel() - 1)
        out.append((centered / torch.sqrt(var + NORM_EPS)).to(f.dtype))
    return out


def cost_volume(
    feat1: torch.Tensor, feat2: torch.Tensor, *, max_displacement: int = 4, method: str = "gemm"
) -> torch.Tensor:
    """Correlation of ``feat1 (B, C, H, W)`` with ``feat2`` shifted by every (dy, dx) in [-r, r]^2.

    Returns ``(B, (2r+1)^2, H, W)`` where channel ``(dy + r) * (2r+1) + (dx + r)`` (dy outer, dx inner) holds
    ``mean_c feat1[c, y, x] * feat2[c, y + dy, x + dx]``, zero outside ``feat2``. This equals the FlowNet
    CUDA correlation with kernel 1 (which divides by k^2 C), so the two are interchangeable.

    ``method="shifts"`` is the plain loop over the (2r+1)^2 shifts of a zero-padded ``feat2`` (the released
    ``compute_cost_volume``; memory-bound). ``"gemm"`` (default, same values) computes, per row shift dy and
    per block of ``GEMM_BLOCK`` columns, all column pairs of the block with one batched matrix product and
    keeps the 2r+1 diagonals: (block + 2r) / (2r + 1) times the multiply-adds (1.8x with blocks of 8),
    but at GEMM speed; 2-4x faster forward and 3-10x faster backward on CPU than the shift loop.
    """
    if feat1.shape != feat2.shape or feat1.ndim != 4:
        raise ValueError(f"cost_volume needs two equal (B, C, H, W) maps, got {tuple(feat1.shape)} "
                         f"and {tuple(feat2.shape)}")
    if method == "gemm":
        return _cost_volume_gemm(feat1, feat2, max_displacement)
    if method == "shifts":
        return _cost_volume_shifts(feat1, feat2, max_displacement)
    raise ValueError(f"cost_volume method must be gemm or shifts, got {method!r}")


# Columns per GEMM block: 8 (8 x 16 pairs per block at r = 4) measured 1.3-1.5x faster than 32 on CPU at
# the 1/8 and 1/4 levels (less wasted work off the band), equal at the coarse levels.
GEMM_BLOCK = 8


def _cost_volume_shifts(feat1: torch.Tensor, feat2: torch.Tensor, r: int) -> torch.Tensor:
    _, _, h, w = feat1.shape
    padded = F.pad(feat2, (r, r, r, r))
    shifts = []
    for dy in range(2 * r + 1):
        rows = padded[:, :, dy:dy + h]
        for dx in range(2 * r + 1):
            shifts.append(torch.mean(feat1 * rows[..., dx:dx + w], dim=1))
    return torch.stack(shifts, dim=1)


def _cost_volume_gemm(feat1: torch.Tensor, feat2: torch.Tensor, r: int) -> torch.Tensor:
    b, c, h, w = feat1.shape
    block = min(GEMM_BLOCK, w)
    num_blocks = -(-w // block)
    wp = num_blocks * block
    # Rows lead so that the row window of each dy is one contiguous batch for matmul (no copy):
    # f1[y, b, k, i, :] = feat1 at column k*block + i; f2[y', b, k, :, j] = feat2 at column k*block + j - r.
    f1 = feat1 / c
    if wp != w:  # F.pad copies even when there is nothing to pad
        f1 = F.pad(f1, (0, wp - w))
    f1 = f1.reshape(b, c, h, num_blocks, block).permute(2, 0, 3, 4, 1).contiguous()
    f2 = F.pad(feat2, (r, r + wp - w, r, r)).unfold(3, block + 2 * r, block)
    f2 = f2.permute(2, 0, 3, 1, 4).contiguous()
    out = []
    for dy in range(2 * r + 1):
        pairs = torch.matmul(f1, f2[dy:dy + h])  # (H, B, blocks, block, block + 2r)
        # pairs[..., i, i + dx] pairs column x = i with column x + dx - r.
        out.extend(pairs.diagonal(offset=dx, dim1=-2, dim2=-1) for dx in range(2 * r + 1))
    # One copy: the diagonals are stacked straight into (D^2, H, B, blocks, block).
    volume = torch.stack(out, dim=0).permute(2, 0, 1, 3, 4).reshape(b, len(out), h, wp)
    return volume[..., :w]
