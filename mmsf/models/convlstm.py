"""Convolutional LSTM of the decoder (paper §3.2 "LSTM with forward warping"; released
models/modules_sceneflow.py, MonoSceneFlowDecoder_LSTM.forward_lstm).

One 3x3 gate convolution maps ``cat(x, h_prev)`` to the i, f, o, g pre-activations (in that order).
Following the paper, the two tanh of a standard ConvLSTM are replaced by LeakyReLU(0.1) ("aiding faster
convergence"). A sequence's first step has no previous state: its hidden state is the input itself and its
cell state is ``cell_init(x)`` (a ``ConvAct``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mmsf.models.layers import LEAKY_SLOPE, ConvAct


class ConvLSTMCell(nn.Module):
    """``x (B, input_channels, H, W)``, ``h, c (B, hidden_channels, H, W)`` -> ``(h', c')``."""

    def __init__(self, *, input_channels: int = 96, hidden_channels: int = 96, kernel_size: int = 3) -> None:
        super().__init__()
        if input_channels != hidden_channels:
            # The first step uses x itself as the hidden state, so the two widths must agree.
            raise ValueError(f"ConvLSTMCell needs input_channels == hidden_channels, got "
                             f"{input_channels} and {hidden_channels}")
        self.hidden_channels = hidden_channels
        self.cell_init = ConvAct(input_channels, hidden_channels, kernel_size=kernel_size)
        self.gates = ConvAct(input_channels + hidden_channels, 4 * hidden_channels, kernel_size=kernel_size,
                             negative_slope=None)

    def initial_state(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """State of a first step: ``(h, c) = (x, cell_init(x))``."""
        return x, self.cell_init(x)

    def forward(self, x: torch.Tensor, h: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        gates = self.gates(torch.cat([x, h], 1))
        n = self.hidden_channels
        # i, f, o are adjacent: one sigmoid for the three gates. One split (its backward is one cat; two
        # slices would each zero-fill a gates-sized gradient).
        ifo, g = gates.split([3 * n, n], dim=1)
        i, f, o = torch.sigmoid(ifo).split(n, dim=1)
        c_next = f * c + i * F.leaky_relu(g, LEAKY_SLOPE)
        h_next = o * F.leaky_relu(c_next, LEAKY_SLOPE)
        return h_next, c_next
