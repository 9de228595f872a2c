"""Warping inside the network: backward feature warping by scene flow, and hidden-state propagation.

* ``warp_by_sceneflow``: the released ``WarpingLayer_SF`` (models/modules_sceneflow.py) — backward-warp a
  feature map of the target frame to the reference frame through the 3D points of the reference disparity
  + scene flow.
* ``StatePropagation``: brings the previous time step's ConvLSTM states into the current frame (paper §3.2,
  models/modules_sceneflow.py, FeatureProp_Softsplat): forward warping by softmax splatting ordered by
  disparity with a validity mask (the paper's method), backward warping with the current backward flow
  (ablation), or no warping (ablation).

Geometry runs in float32 with autocast disabled: bf16 pixel coordinates would be off by pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from mmsf import geometry
from mmsf.models.layers import ConvAct, resize_as
from mmsf.ops import cpu_kernels
from mmsf.ops.precision import at_least_float32
from mmsf.ops.splatting import SplatTargets, softmax_weights, splat_targets

# The released projection clamps pixel coordinates to +-1.5 W (both axes use the width).
PROJECTION_CLAMP = 1.5
# A grid-sampled ones-map must exceed this to count as inside (released WarpingLayer_SF).
INSIDE_THRESHOLD = 0.999


def _project_clamped(points: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    width = points.shape[-1]
    return geometry.project(points, intrinsics).clamp(-PROJECTION_CLAMP * width, PROJECTION_CLAMP * width)


def _points(disparity: torch.Tensor, intrinsics: torch.Tensor, baseline: float) -> torch.Tensor:
    """3D points ``(B, 3, H, W)`` of a disparity map given as a fraction of its own width."""
    disp_px = geometry.normalized_to_pixels(disparity, disparity.shape[-1])
    depth = geometry.disp_to_depth(disp_px, intrinsics[:, 0, 0], baseline)
    return geometry.backproject(depth, intrinsics)


def sceneflow_to_optical_flow(
    sceneflow: torch.Tensor, disparity: torch.Tensor, intrinsics: torch.Tensor, *, baseline: float
) -> torch.Tensor:
    """Optical flow ``(B, 2, H, W)`` in pixels induced by ``sceneflow (B, 3, H, W)`` at the points of
    ``disparity (B, 1, H, W)`` (fraction of width), ``intrinsics (B, 3, 3)`` valid at (H, W)."""
    with torch.autocast(device_type=sceneflow.device.type, enabled=False):
        sceneflow, disparity = at_least_float32(sceneflow), at_least_float32(disparity)
        intrinsics = intrinsics.to(sceneflow.dtype)
        coords = _project_clamped(_points(disparity, intrinsics, baseline) + sceneflow, intrinsics)
        h, w = disparity.shape[-2:]
        return coords - geometry.pixel_grid(h, w, device=coords.device, dtype=coords.dtype)


def warp_by_sceneflow(
    x: torch.Tensor,
    sceneflow: torch.Tensor,
    disparity: torch.Tensor,
    intrinsics: torch.Tensor,
    *,
    baseline: float,
) -> torch.Tensor:
    """Backward-warp ``x (B, C, H, W)`` of the target frame into the reference frame.

    ``sceneflow (B, 3, H, W)`` and ``disparity (B, 1, H, W)`` (fraction of width) belong to the reference
    frame, ``intrinsics (B, 3, 3)`` are valid at (H, W). Bilinear sampling (align_corners=True, zeros
    outside); pixels whose footprint leaves the image are zeroed, as released.
    """
    h, w = x.shape[-2:]
    with torch.autocast(device_type=x.device.type, enabled=False):
        dtype = x.dtype if x.dtype in (torch.float32, torch.float64) else torch.float32
        k = intrinsics.to(dtype)
        points = _points(disparity.to(dtype), k, baseline) + sceneflow.to(dtype)
        coords = _project_clamped(points, k)
        if cpu_kernels.usable(x, coords, dtypes=cpu_kernels.FEATURE_DTYPES):  # CPU inference: one pass
            return cpu_kernels.warp_bilinear(x, coords, INSIDE_THRESHOLD).to(x.dtype)
        xf = at_least_float32(x)
        # max(., 1) guards 1-pixel-wide levels of tiny inputs (the released code divides by zero there).
        scale = torch.tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)], dtype=xf.dtype, device=x.device)
        grid = (coords * scale.reshape(1, 2, 1, 1) - 1.0).permute(0, 2, 3, 1)
        warped = F.grid_sample(xf, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        ones = torch.ones_like(xf[:, :1])
        inside = F.grid_sample(ones, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        warped = warped * (inside > INSIDE_THRESHOLD).to(warped.dtype)
    return warped.to(x.dtype)


PropagationMode = Literal["forward", "backward", "none"]
ValidityMode = Literal["learned", "cosine", "none"]


@dataclass
class Alignment:
    """What one level needs to bring a previous state into the current frame (built by ``prepare``)."""

    mode: PropagationMode
    targets: SplatTargets | None = None  # forward: softmax-splat targets (flow and metric) at the level
    scale: torch.Tensor | None = None  # forward: validity x reset mask / softmax normaliser (B, 1, h, w)
    sceneflow: torch.Tensor | None = None  # backward: current backward scene flow at the level
    disparity: torch.Tensor | None = None  # backward: current disparity at the level
    intrinsics: torch.Tensor | None = None  # backward: intrinsics at the level
    baseline: float = geometry.KITTI_BASELINE

    def __call__(self, state: torch.Tensor) -> torch.Tensor:
        """Align ``state (N, C, h, w)`` of the previous frame to the current frame; N a multiple of the
        alignment's batch B: sample n goes along the flow of sample n % B (both directions' states at
        once)."""
        if self.mode == "none":
            return state
        x = at_least_float32(state)
        if self.mode == "forward" and cpu_kernels.usable(x, self.targets.weight):
            # CPU inference: softmax splat (sum / normaliser) and mask in one pass, all samples at once.
            return cpu_kernels.splat(x, self.targets.index, self.targets.weight,
                                     self.scale.to(x.dtype)).to(state.dtype)
        b = (self.scale if self.mode == "forward" else self.sceneflow).shape[0]
        groups = x.shape[0] // b
        if groups > 1:  # the samples of every group side by side along channels: one warp for all
            x = torch.cat(x.chunk(groups), 1)
        if self.mode == "backward":
            warped = warp_by_sceneflow(x, self.sceneflow, self.disparity, self.intrinsics,
                                       baseline=self.baseline)
        else:  # softmax splat (sum / normaliser) and mask in one multiply, in at least float32
            warped = self.targets.splat(x) * self.scale.to(self.targets.weight.dtype)
        if groups > 1:
            warped = torch.cat(warped.chunk(groups, 1), 0)
        return warped.to(state.dtype)


class StatePropagation(nn.Module):
    """Per-level propagation of ConvLSTM states between time steps (released models/modules_sceneflow.py,
    FeatureProp_Softsplat).

    Forward mode, given the previous centre frame's full-resolution forward optical flow and disparity:

    1. resize both to the level (bilinear); with ``scale_flow`` also rescale the flow to the level's pixel
       units — the released code does not (quirk: at 1/16 it splats 16x too far);
    2. splat a ones-map; if fewer than ``min_valid_fraction`` of the pixels receive mass
       > ``disocclusion_threshold`` the states are reset to zero — counted over the whole batch
       (``reset_scope="batch"``, released) or per sample (``"sample"``);
    3. softmax-splat with metric ``metric_scale * (disparity - metric_offset)`` (nearer wins);
    4. validity: splat the previous frame's normalized features, take the channel dot product with the
       current frame's, and keep pixels where ``validity_conv(score) > validity_threshold`` (``"learned"``,
       released: a 1x1 conv + LeakyReLU that never receives a gradient through the hard threshold, so it
       stays at its random init) or where the cosine similarity exceeds ``validity_threshold`` (``"cosine"``).
    """

    def __init__(
        self,
        *,
        mode: PropagationMode = "forward",
        validity: ValidityMode = "cosine",
        validity_threshold: float = 0.5,
        scale_flow: bool = True,
        reset_scope: Literal["batch", "sample"] = "sample",
        metric_scale: float = 20.0,
        metric_offset: float = 0.4,
        disocclusion_threshold: float = 0.5,
        min_valid_fraction: float = 0.5,
    ) -> None:
        super().__init__()
        if mode not in ("forward", "backward", "none"):
            raise ValueError(f"propagation mode must be forward, backward or none, got {mode!r}")
        if validity not in ("learned", "cosine", "none"):
            raise ValueError(f"validity must be learned, cosine or none, got {validity!r}")
        if reset_scope not in ("batch", "sample"):
            raise ValueError(f"reset_scope must be batch or sample, got {reset_scope!r}")
        self.mode = mode
        self.validity_mode = validity
        self.validity = ConvAct(1, 1, kernel_size=1) if validity == "learned" else None
        self.validity_threshold = validity_threshold
        self.scale_flow = scale_flow
        self.reset_scope = reset_scope
        self.metric_scale = metric_scale
        self.metric_offset = metric_offset
        self.disocclusion_threshold = disocclusion_threshold
        self.min_valid_fraction = min_valid_fraction

    def prepare(
        self,
        *,
        flow_full: torch.Tensor | None,
        disparity_prev_full: torch.Tensor | None,
        feature_prev: torch.Tensor,
        feature_curr: torch.Tensor,
        sceneflow_backward: torch.Tensor | None = None,
        disparity: torch.Tensor | None = None,
        intrinsics: torch.Tensor | None = None,
        baseline: float = geometry.KITTI_BASELINE,
    ) -> Alignment:
        """Build the level's ``Alignment``.

        Forward mode: ``flow_full (B, 2, H, W)`` (detached) and ``disparity_prev_full (B, 1, H, W)`` of the
        previous centre frame at network resolution; ``feature_prev/curr (B, C, h, w)`` normalized encoder
        features of the previous and current centre frames. Backward mode: the current step's
        ``sceneflow_backward``, ``disparity`` and ``intrinsics`` at the level.
        """
        if self.mode == "none":
            return Alignment(mode="none")
        if self.mode == "backward":
            return Alignment(mode="backward", sceneflow=sceneflow_backward, disparity=disparity,
                             intrinsics=intrinsics, baseline=baseline)
        size = tuple(feature_curr.shape[-2:])
        flow = resize_as(flow_full, size)
        if self.scale_flow:
            factor = torch.tensor([size[1] / flow_full.shape[-1], size[0] / flow_full.shape[-2]],
                                  dtype=flow.dtype, device=flow.device)
            flow = flow * factor.reshape(1, 2, 1, 1)
        disp = resize_as(disparity_prev_full, size)
        metric = self.metric_scale * (disp - self.metric_offset)
        # One set of splat targets for the ones-map, the features and the states (same flow, same metric).
        targets = splat_targets(at_least_float32(flow))
        mass = targets.total()
        weighted, normaliser = softmax_weights(targets, metric)
        received = (mass > self.disocclusion_threshold).float()
        if self.reset_scope == "batch":
            keep = received.sum() >= received.numel() * self.min_valid_fraction
        else:
            keep = received.sum(dim=(1, 2, 3), keepdim=True) >= size[0] * size[1] * self.min_valid_fraction
        mask = keep.float().expand_as(received)
        if self.validity_mode != "none":
            mask = mask * self._validity(feature_prev, feature_curr, weighted, normaliser)
        return Alignment(mode="forward", targets=weighted, scale=mask / normaliser)

    def _validity(self, feature_prev, feature_curr, weighted: SplatTargets, normaliser) -> torch.Tensor:
        # The softmax splat of the previous features, rounded to their dtype as a stand-alone splat is.
        warped = (weighted.splat(at_least_float32(feature_prev)) / normaliser).to(feature_prev.dtype)
        warped = at_least_float32(warped)
        curr = feature_curr.to(warped.dtype)
        if self.validity_mode == "cosine" and cpu_kernels.usable(warped, curr):  # CPU inference: one pass
            return cpu_kernels.cosine_above(warped, curr, self.validity_threshold)
        score = (warped * curr).sum(dim=1, keepdim=True)
        if self.validity_mode == "learned":
            return (self.validity(score.to(feature_curr.dtype)) > self.validity_threshold).float()
        cosine = score / (warped.norm(dim=1, keepdim=True) * curr.norm(dim=1, keepdim=True) + 1e-8)
        return (cosine > self.validity_threshold).float()
