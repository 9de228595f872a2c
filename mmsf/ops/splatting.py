"""Forward warping by (softmax) splatting, pure torch (Niklaus & Liu, CVPR 2020; released utils/softsplat.py).

Replaces the released CuPy kernels (which have no CPU path) with ``scatter_add`` on flattened pixel
indices: every source pixel adds its value, weighted bilinearly, to the 4 integer pixels around its target
``(x + u, y + v)``. Contributions to pixels outside the image are dropped, those inside kept (exactly the
kernel's border rule). ``scatter_add``'s backward is a gather, far cheaper than ``index_add``'s here.
Without autograd on the CPU the same sums are one sparse matrix product, in the scatter's order (so
bit-identical to it) and 4-8x faster for the state's channels.
The targets (indices, weights) of a flow are computed once (``splat_targets``) and can serve every map
splatted along it (the state propagation splats a ones-map, features and states along the same flow).
Autograd gives gradients for the input, the metric and the flow (through the bilinear weights); in
training on the CPU the splat is a native kernel with its own backward (``cpu_kernels.splat_trainable``:
the scatter's sums bit for bit, the backward's gathers in one pass).
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from typing import Literal

import torch

from mmsf.geometry import pixel_grid
from mmsf.ops import cpu_kernels
from mmsf.ops.layout import memory_format_of
from mmsf.ops.precision import at_least_float32

SplatMode = Literal["summation", "average", "softmax"]

# Without autograd on the CPU, splat by the sparse product (equal to the scatter bit for bit, faster);
# False forces the scatter everywhere (with mmsf.ops.cpu_kernels off: bench/model.py's "fp32-torch" column).
CPU_INFERENCE_PRODUCT = True


@dataclass(frozen=True)
class SplatTargets:
    """Where every source pixel of a ``(B, *, H, W)`` map lands along one flow, computed once and reused by
    every map splatted along it: the flat indices of its 4 integer target pixels, corners outer (dx, dy =
    (0, 0), (1, 0), (0, 1), (1, 1)), pixels inner, and their bilinear weights (0 for corners outside the
    image, whose index is then 0)."""

    index: torch.Tensor  # (B, 1, 4 H W) int64
    weight: torch.Tensor  # (B, 1, 4 H W)
    height: int
    width: int

    def reweighted(self, per_pixel: torch.Tensor) -> SplatTargets:
        """Targets whose contributions are also scaled by ``per_pixel (B, 1, H, W)`` (of the source)."""
        b, hw = per_pixel.shape[0], self.height * self.width
        weight = self.weight.reshape(b, 1, 4, hw) * per_pixel.reshape(b, 1, 1, hw).to(self.weight.dtype)
        return SplatTargets(index=self.index, weight=weight.reshape(b, 1, 4 * hw), height=self.height,
                            width=self.width)

    def splat(self, values: torch.Tensor) -> torch.Tensor:
        """Summation splatting of ``values (B, C, H, W)`` (in the weights' dtype) -> ``(B, C, H, W)``."""
        b, c = values.shape[:2]
        hw = self.height * self.width
        if CPU_INFERENCE_PRODUCT and cpu_kernels.usable(values, self.weight):
            return cpu_kernels.splat(values, self.index, self.weight)  # bit-identical to the scatter
        if (CPU_INFERENCE_PRODUCT and values.device.type == "cpu"
                and not (torch.is_grad_enabled() and (values.requires_grad or self.weight.requires_grad))):
            # Inference on the CPU: the splat as one sparse (target x source) matrix product, 4-8x faster
            # than the scatter for many channels. Its rows hold their entries in the scatter's order, and
            # the product sums each row's entries in turn, so the result equals the scatter's bit for bit.
            # (pixels x channels) in and out: free views of a channels-last map, one copy of a contiguous one.
            layout = memory_format_of(values)
            with torch.autocast("cpu", enabled=False):  # autocast would cast the product to bf16
                out = self._matrix @ values.permute(0, 2, 3, 1).reshape(b * hw, c)
            out = out.reshape(b, self.height, self.width, c).permute(0, 3, 1, 2)
            return out.contiguous(memory_format=layout)
        if (CPU_INFERENCE_PRODUCT and values.shape[0] == self.weight.shape[0]
                and cpu_kernels.autograd_usable(values, self.weight)):
            # Training on the CPU: the scatter's sums bit for bit, the backward's gathers in one pass.
            return cpu_kernels.splat_trainable(values, self.index, self.weight)
        src = values.reshape(b, c, 1, hw) * self.weight.reshape(b, 1, 4, hw)
        # One scatter for the 4 corners, in place on fresh zeros (the out-of-place variant copies ``out``).
        out = values.new_zeros(b, c, hw)
        out.scatter_add_(2, self.index.expand(b, c, 4 * hw), src.reshape(b, c, 4 * hw))
        return out.reshape(b, c, self.height, self.width)

    @functools.cached_property
    def _matrix(self) -> torch.Tensor:
        """The splat as a CSR matrix ``(B H W, B H W)``: row = target pixel, column = source pixel (block
        diagonal over the batch); built once per targets, reused by every map splatted along them. Within
        a row the entries keep the order in which ``scatter_add_`` adds them (corner, then source pixel):
        the product then sums them in that order (the columns need not ascend for the product)."""
        b, hw = self.weight.shape[0], self.height * self.width
        offsets = torch.arange(b, device=self.index.device).reshape(b, 1) * hw
        rows = (self.index.reshape(b, 4 * hw) + offsets).reshape(-1)
        cols = (torch.arange(hw, device=rows.device).repeat(4).reshape(1, 4 * hw) + offsets).reshape(-1)
        order = torch.sort(rows, stable=True).indices  # by target row, the scatter's order within a row
        crow = torch.zeros(b * hw + 1, dtype=torch.int64, device=rows.device)
        crow[1:] = torch.bincount(rows, minlength=b * hw).cumsum(0)
        with warnings.catch_warnings():  # torch labels its CSR tensors beta; the product used here is plain
            warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
            return torch.sparse_csr_tensor(crow, cols[order], self.weight.detach().reshape(-1)[order],
                                           (b * hw, b * hw), check_invariants=False)

    def total(self) -> torch.Tensor:
        """The splatted weights ``(B, 1, H, W)``: ``splat`` of a ones-map, without building one."""
        b = self.weight.shape[0]
        out = self.weight.new_zeros(b, 1, self.height * self.width)
        out.scatter_add_(2, self.index, self.weight)
        return out.reshape(b, 1, self.height, self.width)


def splat_targets(flow: torch.Tensor) -> SplatTargets:
    """``SplatTargets`` of ``flow (B, 2, H, W)`` in pixels (u = x, v = y); weights in ``flow.dtype``."""
    b, _, h, w = flow.shape
    grid = pixel_grid(h, w, device=flow.device, dtype=flow.dtype)
    target = grid + flow
    tx, ty = target[:, 0], target[:, 1]
    x0, y0 = torch.floor(tx), torch.floor(ty)
    fx, fy = tx - x0, ty - y0
    xi = torch.stack([x0, x0 + 1, x0, x0 + 1], 1)
    yi = torch.stack([y0, y0, y0 + 1, y0 + 1], 1)
    weight = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    # Comparisons on float coordinates also reject NaN/inf targets.
    inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
    index = torch.where(inside, yi * w + xi, torch.zeros_like(xi)).long()
    weight = torch.where(inside, weight, torch.zeros_like(weight))
    return SplatTargets(index=index.reshape(b, 1, 4 * h * w), weight=weight.reshape(b, 1, 4 * h * w),
                        height=h, width=w)


def softmax_weights(targets: SplatTargets, metric: torch.Tensor, *, eps: float = 1e-7):
    """Softmax splatting along ``targets`` with ``metric (B, 1, H, W)``: returns the reweighted targets
    and the normaliser ``sum exp(metric) + eps`` ``(B, 1, H, W)``; the softmax splat of ``x`` is
    ``targets.splat(x) / normaliser``."""
    weighted = targets.reweighted(torch.exp(metric.to(targets.weight.dtype)))
    return weighted, weighted.total() + eps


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
    targets = splat_targets(flow.to(x.dtype))
    if mode == "summation":
        return targets.splat(x).to(input.dtype)
    if mode == "average":
        return (targets.splat(x) / (targets.total() + eps)).to(input.dtype)
    if mode == "softmax":
        if metric is None or metric.shape != (x.shape[0], 1, *x.shape[-2:]):
            got = None if metric is None else tuple(metric.shape)
            raise ValueError(f"softsplat softmax mode needs metric (B, 1, H, W), got {got}")
        # exp(metric) scales the bilinear weights (one channel) instead of the input (all channels).
        weighted, normaliser = softmax_weights(targets, metric, eps=eps)
        return (weighted.splat(x) / normaliser).to(input.dtype)
    raise ValueError(f"softsplat mode must be summation, average or softmax, got {mode!r}")
