"""Forward warping by (softmax) splatting, pure torch (Niklaus & Liu, CVPR 2020; facts §1.7).

Replaces the released CuPy kernels (which have no CPU path) with ``scatter_add`` on flattened pixel
indices: every source pixel adds its value, weighted bilinearly, to the 4 integer pixels around its target
``(x + u, y + v)``. Contributions to pixels outside the image are dropped, those inside kept (exactly the
kernel's border rule). ``scatter_add``'s backward is a gather, far cheaper than ``index_add``'s here.
Autograd gives gradients for the input, the metric and the flow (through the bilinear weights).
"""

from __future__ import annotations

from typing import Literal

import torch

from mmsf.geometry import pixel_grid
from mmsf.models.layers import at_least_float32

SplatMode = Literal["summation", "average", "softmax"]


def _splat_sum(values: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Summation splatting of ``values (B, C, H, W)`` along ``flow (B, 2, H, W)`` (pixels; u = x, v = y)."""
    b, c, h, w = values.shape
    grid = pixel_grid(h, w, device=flow.device, dtype=flow.dtype)
    target = grid + flow
    tx, ty = target[:, 0], target[:, 1]
    x0, y0 = torch.floor(tx), torch.floor(ty)
    fx, fy = tx - x0, ty - y0
    src = values.reshape(b, c, h * w)
    out = values.new_zeros(b, c, h * w)
    for ox, oy, weight in (
        (0, 0, (1 - fx) * (1 - fy)),
        (1, 0, fx * (1 - fy)),
        (0, 1, (1 - fx) * fy),
        (1, 1, fx * fy),
    ):
        xi, yi = x0 + ox, y0 + oy
        # Comparisons on float coordinates also reject NaN/inf targets.
        inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
        flat = torch.where(inside, yi * w + xi, torch.zeros_like(xi))
        index = flat.long().reshape(b, 1, h * w)
        weight = torch.where(inside, weight, torch.zeros_like(weight)).reshape(b, 1, h * w)
        # In place on the fresh zeros: the out-of-place variant would copy ``out`` four times.
        out.scatter_add_(2, index.expand(b, c, h * w), src * weight.to(src.dtype))
    return out.reshape(b, c, h, w)


def softsplat(
    input: torch.Tensor,
    flow: torch.Tensor,
    *,
    mode: SplatMode,
    metric: torch.Tensor | None = None,
    eps: float = 1e-7,
) -> torch.Tensor:
    """Forward-warp ``input (B, C, H, W)`` with optical ``flow (B, 2, H, W)`` in pixels.

    * ``summation``: sum of bilinearly weighted contributions (a ones-map gives the disocclusion mass);
    * ``average``:  sum / (sum of weights + eps);
    * ``softmax``:  sum of ``exp(metric) * input`` / (sum of ``exp(metric)`` + eps), ``metric (B, 1, H, W)``;
      larger metric wins collisions (the network uses disparity, i.e. nearer points win).

    Computed in at least float32 (bf16 accumulation of many contributions is too coarse), returned in
    ``input.dtype``. Pixels nobody splats to are 0 in every mode.
    """
    if input.ndim != 4 or flow.ndim != 4 or flow.shape[1] != 2:
        raise ValueError(f"softsplat needs input (B, C, H, W) and flow (B, 2, H, W), got "
                         f"{tuple(input.shape)} and {tuple(flow.shape)}")
    if input.shape[0] != flow.shape[0] or input.shape[-2:] != flow.shape[-2:]:
        raise ValueError(f"softsplat: input {tuple(input.shape)} and flow {tuple(flow.shape)} disagree")
    x = at_least_float32(input)
    flow = flow.to(x.dtype)
    if mode == "summation":
        return _splat_sum(x, flow).to(input.dtype)
    if mode == "average":
        x = torch.cat([x, torch.ones_like(x[:, :1])], 1)
    elif mode == "softmax":
        if metric is None or metric.shape != (x.shape[0], 1, *x.shape[-2:]):
            got = None if metric is None else tuple(metric.shape)
            raise ValueError(f"softsplat softmax mode needs metric (B, 1, H, W), got {got}")
        weight = torch.exp(metric.to(x.dtype))
        x = torch.cat([x * weight, weight], 1)
    else:
        raise ValueError(f"softsplat mode must be summation, average or softmax, got {mode!r}")
    out = _splat_sum(x, flow)
    return (out[:, :-1] / (out[:, -1:] + eps)).to(input.dtype)

