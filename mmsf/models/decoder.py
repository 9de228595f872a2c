"""Split decoder of one pyramid level (paper §3.1 "split-decoder design", Fig. 3c; released
models/modules_sceneflow.py, MonoSceneFlowDecoder_LSTM).

A shared trunk of three ``ConvAct`` (128, 128, 96 channels), then (optionally) the ConvLSTM, then two
heads of 64, 32 channels and an activation-free output layer: 3-channel scene flow (metres, camera frame,
no output activation) and a 1-channel disparity logit. One instance per level, shared by the forward and
the backward direction.
"""

from __future__ import annotations

import torch
from torch import nn

from mmsf.models.convlstm import ConvLSTMCell
from mmsf.models.layers import ConvAct


def _head(in_channels: int, channels: tuple[int, ...], out_channels: int) -> nn.Sequential:
    chans = (in_channels, *channels)
    layers = [ConvAct(a, b) for a, b in zip(chans[:-1], chans[1:])]
    layers.append(ConvAct(chans[-1], out_channels, negative_slope=None))
    return nn.Sequential(*layers)


class SceneFlowDecoder(nn.Module):
    """Decode one level: ``x (B, in_channels, H, W)`` -> feature, scene flow, disparity logit, cell.

    ``lstm`` is run only when ``recurrent`` is true. ``recurrent=False`` with an ``lstm`` reproduces the
    released level 0, whose LSTM, cell-init and validity weights exist (and are stored) but are never used.
    ``propagation`` (a ``warping.StatePropagation``) is held here only because its parameters belong to
    the level; the network calls it.
    """

    def __init__(
        self,
        *,
        in_channels: int,
        trunk_channels: tuple[int, ...] = (128, 128, 96),
        head_channels: tuple[int, ...] = (64, 32),
        lstm: ConvLSTMCell | None = None,
        propagation: nn.Module | None = None,
        recurrent: bool = True,
    ) -> None:
        super().__init__()
        chans = (in_channels, *trunk_channels)
        self.in_channels = in_channels
        self.feature_channels = trunk_channels[-1]
        self.trunk = nn.Sequential(*(ConvAct(a, b) for a, b in zip(chans[:-1], chans[1:])))
        self.sceneflow_head = _head(self.feature_channels, tuple(head_channels), 3)
        self.disparity_head = _head(self.feature_channels, tuple(head_channels), 1)
        self.lstm = lstm
        self.propagation = propagation
        self.recurrent = recurrent and lstm is not None

    def forward(
        self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``state`` = (h, c) of the previous time step, already aligned to this frame; None at the first.

        Returns ``(feature (B, 96, H, W), sceneflow (B, 3, H, W), disparity_logit (B, 1, H, W), cell)``;
        the feature is the LSTM hidden state when recurrent, and ``cell`` is None when not recurrent.
        """
        if x.shape[1] != self.in_channels:
            raise ValueError(f"decoder expects {self.in_channels} input channels, got {tuple(x.shape)}")
        feature = self.trunk(x)
        cell = None
        if self.recurrent:
            if state is None:
                feature, cell = self.lstm.initial_state(feature)
            else:
                feature, cell = self.lstm(feature, *state)
        return feature, self.sceneflow_head(feature), self.disparity_head(feature), cell
