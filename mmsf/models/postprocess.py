"""Horizontal-flip runs and Monodepth flip post-processing (released models/model_monosceneflow.py,
MonoSceneFlow.forward; the post-processing of losses.py, Eval_SceneFlow_KITTI_Train_Multi).

``flipped_forward`` runs the model on mirrored frames with mirrored intrinsics (cx' = W - 1 - cx, or
W - cx as released for a model built with ``released_flip_intrinsics``) and mirrors the results back
(scene flow x negated). It gives the right-view disparity in training (pass the right frames and right
intrinsics) and the second half of ``flip_postprocess``.

``flip_postprocess`` blends the two runs as Monodepth does: with the normalized column g in [0, 1],
m_L = 1 - clamp(20 (g - 0.05), 0, 1) and m_R its mirror,
result = m_R * pred + m_L * flipped_back + (1 - m_L - m_R) * (pred + flipped_back) / 2,
so the left border (where the original run sees least context) comes from the flipped run and vice versa.
"""

from __future__ import annotations

import torch
from torch import nn

from mmsf import geometry
from mmsf.models.outputs import SceneFlowOutput


def flipped_forward(model: nn.Module, frames: torch.Tensor, intrinsics: torch.Tensor) -> SceneFlowOutput:
    """Run ``model`` on horizontally flipped ``frames (B, T, 3, H, W)``; results mirrored back."""
    # Mirroring column u to W-1-u maps cx to W-1-cx (the loader's exact convention); the released code
    # uses W-cx, a 1 px principal-point error (docs/deviations.md), which the ``official`` preset keeps.
    width = frames.shape[-1] if getattr(model, "released_flip_intrinsics", False) else frames.shape[-1] - 1
    out = model(geometry.flip_image(frames), geometry.flip_intrinsics(intrinsics, width))
    return out.map(geometry.flip_image, geometry.flip_sceneflow)


def blend_flipped(pred: torch.Tensor, flipped_back: torch.Tensor) -> torch.Tensor:
    """Monodepth blending of ``pred`` and the mirrored-back flipped prediction, both ``(..., H, W)``."""
    w = pred.shape[-1]
    g = torch.linspace(0.0, 1.0, w, device=pred.device, dtype=pred.dtype)
    left = 1.0 - torch.clamp(20.0 * (g - 0.05), 0.0, 1.0)
    right = torch.flip(left, dims=[0])
    mean = 0.5 * (pred + flipped_back)
    return right * pred + left * flipped_back + (1.0 - left - right) * mean


def flip_postprocess(model: nn.Module, frames: torch.Tensor, intrinsics: torch.Tensor) -> SceneFlowOutput:
    """Flip-post-processed outputs (all scales, all time steps) of ``model`` on ``frames``."""
    out = model(frames, intrinsics)
    return out.zip_map(flipped_forward(model, frames, intrinsics), blend_flipped, blend_flipped)
