"""The constant reference predictor: one disparity everywhere and zero scene flow.

Not a paper component: it is the floor every trained model must clear ("median disparity of the
training set, zero scene flow"). It has the network's contract (``SceneFlowOutput``, finest scale
first) so that evaluate / export-kitti / infer treat it like any other checkpoint.
"""

from __future__ import annotations

import torch
from torch import nn

from mmsf.models.outputs import SceneFlowOutput


class ConstantSceneFlow(nn.Module):
    """Predicts ``disparity`` (a fraction of the image width) everywhere and zero scene flow.

    Args:
        disparity: the constant disparity as a fraction of the image width (e.g. median px / width).
        num_scales: output scales (the network has 4: 1, 1/2, 1/4, 1/8 of the input).
        frames_per_step: 3 (triplets, T-2 outputs) like the multi-frame presets.
    """

    def __init__(self, *, disparity: float, num_scales: int = 4, frames_per_step: int = 3):
        super().__init__()
        if not 0.0 < disparity < 1.0:
            raise ValueError(f"constant disparity must be a fraction of the width in (0, 1), got {disparity}")
        # A buffer, so it travels in the state dict and checkpoints are self-describing.
        self.register_buffer("disparity", torch.tensor(float(disparity)))
        self.num_scales = num_scales
        self.frames_per_step = frames_per_step

    def forward(self, frames: torch.Tensor, intrinsics: torch.Tensor) -> SceneFlowOutput:
        if frames.ndim != 5 or frames.shape[2] != 3:
            raise ValueError(f"frames must be (B, T, 3, H, W), got {tuple(frames.shape)}")
        b, t, _, h, w = frames.shape
        if t < self.frames_per_step:
            raise ValueError(f"need at least {self.frames_per_step} frames, got {t}")
        steps = t - self.frames_per_step + 1
        disp, sf = [], []
        for s in range(self.num_scales):
            # the encoder's stride-2 convolutions round up (ceil(h / 2) per level), so the scales do too
            hs, ws = -(-h // (1 << s)), -(-w // (1 << s))
            disp.append(self.disparity.to(frames.dtype).expand(b, steps, 1, hs, ws).clone())
            sf.append(frames.new_zeros(b, steps, 3, hs, ws))
        return SceneFlowOutput(
            disparity=disp, sceneflow_forward=sf, sceneflow_backward=[x.clone() for x in sf]
        )
