"""Per-pair disparity scale of training in the wild (Multi-Mono-SF supplementary, "Self-Supervised
Learning in the Wild"; the released ``--calculate_disparity_scale``).

Only the disparity term sees each pair's real scale, through d = a d_norm + b with a, b fitted by least
squares (``mmsf.wild.scale_fit``) against a pseudo disparity: the horizontal part of the network's own
left -> right optical flow (``stereo_pseudo_disparity``, the released ``find_disparity_scale``) or, with
``loss.pseudo_disparity: sgbm``, block matching of the pair (``sgbm_pseudo_disparity``);
``loss.disparity_fit_mode: ratio`` fits a alone (b = 0). ``fit_batch_scale`` does both for a batch.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch
from torch import nn

from mmsf.geometry import pixel_grid
from mmsf.models.warping import sceneflow_to_optical_flow
from mmsf.ops.sampling import sample
from mmsf.wild.camera import CONVENTION_BASELINE_M
from mmsf.wild.scale_fit import MIN_PIXELS, DisparityFit, fit_disparity_ratio, fit_disparity_scale

# released losses.py fb_consistency_mask: |f_lr + f_rl(x + f_lr)|^2 < 0.01 (|f_lr|^2 + |f_rl|^2) + 0.05
FB_ALPHA1, FB_ALPHA2 = 0.01, 0.05


def _fb_consistent(flow_ab: torch.Tensor, flow_ba: torch.Tensor) -> torch.Tensor:
    h, w = flow_ab.shape[-2:]
    back = sample(flow_ba, pixel_grid(h, w, device=flow_ab.device, dtype=flow_ab.dtype) + flow_ab)
    sq_diff = ((flow_ab + back) ** 2).sum(dim=1, keepdim=True)
    sq_sum = (flow_ab**2).sum(dim=1, keepdim=True) + (back**2).sum(dim=1, keepdim=True)
    return sq_diff < FB_ALPHA1 * sq_sum + FB_ALPHA2


@torch.no_grad()
def stereo_pseudo_disparity(model: nn.Module, left: torch.Tensor, right: torch.Tensor, k: torch.Tensor
                            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Pseudo disparity of each left image from the network's own stereo optical flow.

    left, right ``(N, 3, H, W)`` rectified pairs, k ``(N, 3, 3)`` at (H, W). The stereo pair is fed as a
    clip: (R, L, R) for the left -> right flow and (L, R, L) for right -> left (both directions of the
    triplet point to the other view and are averaged; the two-frame model gets (L, R) and (R, L)); the
    scene flow is projected to optical flow with the network's own disparity, the vertical part is
    dropped (released ``compute_disparity_scale``). Returns (pseudo disparity ``(N, 1, H, W)`` as a
    fraction of the width = -flow_x / W, valid ``(N, 1, H, W)`` bool: forward-backward consistent with
    the released thresholds and positive).
    """
    n, w = left.shape[0], left.shape[-1]
    if getattr(model, "min_frames", 3) == 2:
        clips = torch.cat([torch.stack([left, right], 1), torch.stack([right, left], 1)])
    else:
        clips = torch.cat([torch.stack([right, left, right], 1), torch.stack([left, right, left], 1)])
    kk = torch.cat([k, k]).to(left.dtype)
    out = model(clips, kk)
    disp = out.disparity[0][:, 0].float()
    baseline = getattr(model, "baseline", CONVENTION_BASELINE_M)
    flow = sceneflow_to_optical_flow(out.sceneflow_forward[0][:, 0].float(), disp, kk.float(),
                                     baseline=baseline)
    if getattr(model, "min_frames", 3) != 2:
        flow_b = sceneflow_to_optical_flow(out.sceneflow_backward[0][:, 0].float(), disp, kk.float(),
                                           baseline=baseline)
        flow = (flow + flow_b) / 2
    flow = torch.cat([flow[:, :1], torch.zeros_like(flow[:, 1:])], dim=1)  # horizontal part only
    lr, rl = flow[:n], flow[n:]
    pseudo = -lr[:, :1] / w
    valid = _fb_consistent(lr, rl) & (pseudo > 0)
    return pseudo, valid


SGBM_MAX_DISPARITY = 0.15  # search range as a fraction of the width (web stereo: a few % of it)
SGBM_BLOCK = 5


def sgbm_pseudo_disparity(left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pseudo disparity of each left image by semi-global block matching (OpenCV ``StereoSGBM``, Hirschmueller
    PAMI 2008) of the rectified pair, on the grey images: the same quantity as
    ``stereo_pseudo_disparity`` (the horizontal correspondence between the two views), measured instead
    of predicted (``loss.pseudo_disparity: sgbm``, docs/deviations.md).

    left, right ``(N, 3, H, W)`` in [0, 1]. Search range 0 .. ``SGBM_MAX_DISPARITY`` W (at least 16 px),
    sub-pixel (1/16), with OpenCV's uniqueness and left-right checks. Returns (pseudo disparity ``(N, 1,
    H, W)`` as a fraction of the width, valid ``(N, 1, H, W)`` bool: matched and positive) on left's device.
    Runs on the CPU (a GPU batch is copied there and back: a few stereo pairs per step).
    """
    if left.shape != right.shape or left.ndim != 4 or left.shape[1] != 3:
        raise ValueError(f"sgbm_pseudo_disparity: left and right must be (N, 3, H, W) of one shape, got "
                         f"{tuple(left.shape)} and {tuple(right.shape)}")
    n, _, h, w = left.shape
    num = 16 * max(1, math.ceil(SGBM_MAX_DISPARITY * w / 16))
    area = SGBM_BLOCK * SGBM_BLOCK
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=SGBM_BLOCK, P1=8 * area,
                                    P2=32 * area, disp12MaxDiff=1, uniquenessRatio=10,
                                    mode=cv2.STEREO_SGBM_MODE_HH)
    weights = torch.tensor([0.299, 0.587, 0.114], dtype=torch.float32).view(1, 3, 1, 1)

    def grey(images: torch.Tensor) -> np.ndarray:
        g = (images.detach().float().cpu() * weights).sum(1).mul(255.0).round().clamp(0, 255)
        return g.to(torch.uint8).numpy()

    gl, gr = grey(left), grey(right)
    disp = np.stack([matcher.compute(gl[i], gr[i]) for i in range(n)]).astype(np.float32) / 16.0
    disp = torch.from_numpy(disp)[:, None].to(left.device)
    return disp / w, disp > 0


@torch.no_grad()
def fit_batch_scale(model: nn.Module, *, left: torch.Tensor, right: torch.Tensor, k: torch.Tensor,
                    disparity: torch.Tensor, min_pixels: int = MIN_PIXELS,
                    pseudo_disparity: str = "network", mode: str = "affine") -> DisparityFit:
    """(a, b) per stereo pair: ``disparity (N, 1, h, w)`` (the network's normalised disparity of the left
    images, any scale of the output pyramid) against the pseudo disparity of ``left``/``right`` ``(N, 3,
    H, W)`` with ``k (N, 3, 3)``: the network's stereo flow (``"network"``) or block matching
    (``"sgbm"``); ``mode`` "affine" (least squares, the paper) or "ratio" (``fit_disparity_ratio``). Both
    as fractions of the width, so b is one too."""
    if mode not in ("affine", "ratio"):
        raise ValueError(f"fit_batch_scale: mode must be 'affine' or 'ratio', got {mode!r}")
    if pseudo_disparity == "network":
        pseudo, valid = stereo_pseudo_disparity(model, left, right, k)
    elif pseudo_disparity == "sgbm":
        pseudo, valid = sgbm_pseudo_disparity(left, right)
    else:
        raise ValueError(f"fit_batch_scale: pseudo_disparity must be 'network' or 'sgbm', got "
                         f"{pseudo_disparity!r}")
    x = disparity.detach().float()
    if x.shape[-2:] != pseudo.shape[-2:]:
        x = torch.nn.functional.interpolate(x, size=pseudo.shape[-2:], mode="bilinear", align_corners=True)
    fit = fit_disparity_scale if mode == "affine" else fit_disparity_ratio
    return fit(x.flatten(1), pseudo.flatten(1), valid.flatten(1), min_pixels=min_pixels)
