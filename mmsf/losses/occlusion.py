"""Occlusion masks of the self-supervised loss (released losses.py, Loss_SceneFlow_SelfSup_Multi; paper supp.
Table 8).

Every mask is boolean ``(B, 1, H, W)``, True = visible, and detached (computed without gradients).

* ``disocclusion_mask``: forward-splat a ones-map with a flow (summation splatting); pixels of the
  target that receive more than 0.499 are visible. If fewer than half of all pixels of the batch are
  visible the mask is all ones (released rule, "for a better convergence in the early stage").
* ``fb_consistency_mask``: the forward-backward check of UFlow (Jonschkowski et al. 2020), the
  alternative the paper compares against: visible where
  ``|f_ab + f_ba(x + f_ab)|^2 < 0.01 (|f_ab|^2 + |f_ba(x + f_ab)|^2) + 0.5``.
  It has no "< half visible" fallback (UFlow has none either).

``OCCLUSION_MASKS`` maps ``SelfSupLossConfig.occlusion`` to a function
``(*, flow_ab, flow_ba) -> mask on view a`` so that the loss never branches on the variant.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from mmsf.geometry import pixel_grid
from mmsf.ops.sampling import sample
from mmsf.ops.splatting import softsplat

DISOCC_THRESHOLD = 0.499
MIN_VISIBLE_FRACTION = 0.5
FB_ALPHA1 = 0.01
FB_ALPHA2 = 0.5  # pixels^2, UFlow's constant


def _check_flow(flow: torch.Tensor, name: str) -> None:
    if flow.ndim != 4 or flow.shape[1] != 2:
        raise ValueError(f"{name} must be an optical flow (B, 2, H, W), got {tuple(flow.shape)}")


@torch.no_grad()
def disocclusion_mask(*, flow: torch.Tensor) -> torch.Tensor:
    """Visibility in the *target* view of ``flow`` ``(B, 2, H, W)`` (pixels): ``(B, 1, H, W)`` bool.

    A target pixel is visible if some source pixel lands on it (splatted ones-map > 0.499). The
    "< half visible -> all ones" rule is applied to the whole batch at once, as released.
    """
    _check_flow(flow, "disocclusion_mask: flow")
    flow = flow.detach()
    ones = torch.ones_like(flow[:, :1])
    mask = softsplat(ones, flow, mode="summation") > DISOCC_THRESHOLD
    if mask.sum() < mask.numel() * MIN_VISIBLE_FRACTION:
        mask = torch.ones_like(mask)
    return mask


def disparity_as_flow(disparity: torch.Tensor, *, sign: float) -> torch.Tensor:
    """Horizontal flow ``(B, 2, H, W)`` in pixels from a disparity ``(B, 1, H, W)`` (fraction of width).

    sign = -1: left -> right flow of the left view; +1: right -> left flow of the right view.
    """
    width = disparity.shape[-1]
    return torch.cat([sign * disparity * width, torch.zeros_like(disparity)], dim=1)


@torch.no_grad()
def stereo_disocclusion_mask(*, disparity_right: torch.Tensor) -> torch.Tensor:
    """Visibility in the left view from the right-view disparity ``(B, 1, H, W)`` (fraction of width).

    A right pixel u_r sees left pixel u_r + d_R * W, so the right ones-map is splatted by +d_R * W.
    """
    return disocclusion_mask(flow=disparity_as_flow(disparity_right, sign=1.0))


@torch.no_grad()
def fb_consistency_mask(*, flow_ab: torch.Tensor, flow_ba: torch.Tensor) -> torch.Tensor:
    """Forward-backward consistency of ``flow_ab`` (on view a) and ``flow_ba`` (on view b), in pixels.

    Both ``(B, 2, H, W)``; returns the visibility of view a ``(B, 1, H, W)`` bool. flow_ba is sampled
    at x + flow_ab (zero outside the image, which then usually fails the check).
    """
    _check_flow(flow_ab, "fb_consistency_mask: flow_ab")
    _check_flow(flow_ba, "fb_consistency_mask: flow_ba")
    h, w = flow_ab.shape[-2:]
    grid = pixel_grid(h, w, device=flow_ab.device, dtype=flow_ab.dtype)
    back = sample(flow_ba.detach(), grid + flow_ab.detach())
    sq_diff = ((flow_ab + back) ** 2).sum(dim=1, keepdim=True)
    sq_sum = (flow_ab**2).sum(dim=1, keepdim=True) + (back**2).sum(dim=1, keepdim=True)
    return sq_diff < FB_ALPHA1 * sq_sum + FB_ALPHA2


def mask_by_disocclusion(*, flow_ab: torch.Tensor, flow_ba: torch.Tensor) -> torch.Tensor:
    """Visibility of view a as the disocclusion of b -> a (``flow_ab`` is not needed)."""
    del flow_ab  # uniform signature with mask_by_fb_check
    return disocclusion_mask(flow=flow_ba)


def mask_by_fb_check(*, flow_ab: torch.Tensor, flow_ba: torch.Tensor) -> torch.Tensor:
    """Visibility of view a by the forward-backward consistency check."""
    return fb_consistency_mask(flow_ab=flow_ab, flow_ba=flow_ba)


OCCLUSION_MASKS: dict[str, Callable[..., torch.Tensor]] = {
    "disocclusion": mask_by_disocclusion,
    "fb_check": mask_by_fb_check,
}
