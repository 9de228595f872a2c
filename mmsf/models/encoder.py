"""Feature pyramid encoder (paper §3.1; released models/modules_sceneflow.py, FeatureExtractor).

Five levels, each a stride-2 ``ConvAct`` followed by a stride-1 ``ConvAct``. The encoder is shared by
all frames; the network encodes every frame of a clip once, in one batched call.
"""

from __future__ import annotations

import torch
from torch import nn

from mmsf.models.layers import ConvAct


class FeaturePyramidEncoder(nn.Module):
    """``(N, 3, H, W)`` images -> list of features, **coarsest first**.

    With ``channels=(32, 64, 96, 128, 192)`` the list holds ``(N, 192, H/32, W/32)``,
    ``(N, 128, H/16, W/16)``, ..., ``(N, 32, H/2, W/2)`` (sizes round up: a stride-2 3x3 conv gives
    ceil(h / 2)).
    """

    def __init__(self, *, in_channels: int = 3, channels: tuple[int, ...] = (32, 64, 96, 128, 192)) -> None:
        super().__init__()
        self.channels = tuple(channels)
        chans = (in_channels, *self.channels)
        self.levels = nn.ModuleList(
            nn.Sequential(ConvAct(c_in, c_out, stride=2), ConvAct(c_out, c_out))
            for c_in, c_out in zip(chans[:-1], chans[1:])
        )

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        if images.ndim != 4:
            raise ValueError(f"encoder input must be (N, C, H, W), got {tuple(images.shape)}")
        features = []
        x = images
        for level in self.levels:
            x = level(x)
            features.append(x)
        return features[::-1]
