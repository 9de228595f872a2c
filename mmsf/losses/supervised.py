"""Semi-supervised fine-tuning loss (released losses.py, Loss_SceneFlow_SemiSupFinetune_Multi), with the
released bug fixed.

total = U * (m / U) + D * (m / D) + F * (m / F), m = max(U, D, F), factors detached, where
* U: the self-supervised total of the same clip (``selfsup_loss``),
* D = sum_s w_s (D1_s + D2_s), F = sum_s w_s F_s over the 4 output scales (w = 4, 2, 1, 1), each scale's
  prediction of the *last* time step bilinearly upsampled (align_corners=True) to the GT size:
  - D1: mean |disp_occ_0 - d| over valid pixels, d = disparity * GT width (pixels);
  - D2: mean |disp_occ_1 - d_next| over valid pixels, d_next = f b / (clamp(f b / (d + 1e-4)) + sf_z);
  - F: mean (|flow_pred - flow_occ|_2 + 0.01)^0.4 over valid pixels, flow_pred projected from the
    scene flow with the GT-resolution intrinsics ``gt.k`` (the cropped original K, not the augmented one);
    with ``flow_penalty="epe"`` the plain end-point error |flow_pred - flow_occ|_2 instead.

The released penalty's slope 0.4 (e + 0.01)^-0.6 falls as the error e grows: a model whose flow is
already close weighs the last small errors most, but a young model's large errors on a small region (a
moving object: 5 % of the pixels, 12 px off) get a tenth of the background's pull, and a short
fine-tuning leaves them where they are. The end-point error pulls every pixel alike (not in the paper;
the synthetic recipe uses it, docs/deviations.md).

Released bug (losses.py, Loss_SceneFlow_SemiSupFinetune_Multi.__init__): its constructor builds the census
loss in place of the self-supervised loss and crashes on the first call. Here the caller passes the
self-supervised total in, which is what the released code intended and what Self-Mono-SF does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F

from mmsf.geometry import KITTI_BASELINE, disp_to_depth, disparity_next, sceneflow_to_flow
from mmsf.losses.census import robust_abs
from mmsf.losses.selfsup import max_balance
from mmsf.ops.reductions import channel_norm


@dataclass(frozen=True)
class FinetuneLossConfig:
    """scale_weights: one per output scale, finest first; baseline: stereo baseline (m) of the GT;
    flow_penalty: "robust" (released, (e + 0.01)^0.4) or "epe" (the end-point error e) of the flow term."""

    scale_weights: tuple[float, ...] = (4.0, 2.0, 1.0, 1.0)
    baseline: float = KITTI_BASELINE
    flow_penalty: Literal["robust", "epe"] = "robust"


def _valid_mean(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over ``valid`` pixels, pooled over the batch; 0 if none is valid.

    The released code takes ``values[valid].mean()``, which is NaN for an empty mask.
    """
    v = valid.to(values.dtype)
    return (values * v).sum() / v.sum().clamp(min=1.0)


def _upsample(x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    return F.interpolate(x, size=hw, mode="bilinear", align_corners=True)


def supervised_terms(
    *, disparity: torch.Tensor, sceneflow: torch.Tensor, gt: Any, baseline: float,
    flow_penalty: str = "robust",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(D1, D2, F) of one scale: disparity ``(B, 1, h, w)`` fraction of width, sceneflow ``(B, 3, h, w)`` m.

    gt: a ``KittiGT`` (maps ``(B, 1|2, Hg, Wg)`` in pixels, bool ``*_valid`` masks, ``k`` ``(B, 3, 3)``).
    """
    hg, wg = gt.disp_occ_0.shape[-2:]
    disp_px = _upsample(disparity, (hg, wg)) * wg
    sf = _upsample(sceneflow, (hg, wg))
    fx = gt.k[:, 0, 0].to(disp_px.dtype)
    d1 = _valid_mean((gt.disp_occ_0 - disp_px).abs(), gt.disp_occ_0_valid)
    d_next = disparity_next(disp_px, sf[:, 2:3], fx, baseline)
    d2 = _valid_mean((gt.disp_occ_1 - d_next).abs(), gt.disp_occ_1_valid)
    flow = sceneflow_to_flow(sf, disp_to_depth(disp_px, fx, baseline), gt.k.to(disp_px.dtype))
    epe = channel_norm(flow - gt.flow_occ)
    if flow_penalty not in ("robust", "epe"):
        raise ValueError(f"flow_penalty must be robust or epe, got {flow_penalty!r}")
    f = _valid_mean(robust_abs(epe) if flow_penalty == "robust" else epe, gt.flow_occ_valid)
    return d1, d2, f


def finetune_loss(
    *, selfsup_total: torch.Tensor, output_pp: Any, gt: Any, config: FinetuneLossConfig
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Semi-supervised loss of one batch.

    selfsup_total: scalar from ``selfsup_loss`` on the same clip; output_pp: the flip-post-processed
    ``SceneFlowOutput`` (with gradients), lists finest first, disparity ``(B, S, 1, h, w)`` and
    sceneflow_forward ``(B, S, 3, h, w)``; the last step S - 1 is supervised (its disparity is the source
    frame of its forward scene flow in both the multi-frame and the two-frame layouts);
    gt: ``KittiGT`` or None.
    Returns (total, parts). Without GT (None, or no valid flow pixel in the batch: the KITTI-raw half
    of the fine-tuning mix) total = selfsup_total and parts = {"selfsup", "total"}; otherwise parts has
    "selfsup", "disp" (sum_s w_s (D1 + D2)), "disp1", "disp2", "flow" (scale-weighted) and "total".
    """
    if gt is None or not bool(gt.flow_occ_valid.any()):
        return selfsup_total, {"selfsup": selfsup_total.detach(), "total": selfsup_total.detach()}
    if len(config.scale_weights) != len(output_pp.disparity):
        raise ValueError(f"finetune_loss: {len(config.scale_weights)} scale_weights for "
                         f"{len(output_pp.disparity)} output scales")
    zero = selfsup_total.new_zeros(())
    disp1, disp2, flow = zero, zero, zero
    for weight, disparity, sceneflow in zip(config.scale_weights, output_pp.disparity,
                                            output_pp.sceneflow_forward):
        d1, d2, f = supervised_terms(disparity=disparity[:, -1], sceneflow=sceneflow[:, -1], gt=gt,
                                     baseline=config.baseline, flow_penalty=config.flow_penalty)
        disp1, disp2, flow = disp1 + weight * d1, disp2 + weight * d2, flow + weight * f
    disp = disp1 + disp2
    total = max_balance([selfsup_total, disp, flow])
    parts = {"selfsup": selfsup_total.detach(), "disp": disp.detach(), "disp1": disp1.detach(),
             "disp2": disp2.detach(), "flow": flow.detach(), "total": total.detach()}
    return total, parts
