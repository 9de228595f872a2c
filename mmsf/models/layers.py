"""Convolution building blocks shared by the encoder, the decoders and the ConvLSTM (released
models/modules_sceneflow.py, conv).

``ConvAct`` is the released code's ``conv(a, b)``: a 3x3 (by default) stride-1 convolution with bias and
"same" padding, followed by LeakyReLU(0.1); with ``negative_slope=None`` it is the activation-free
``conv-noact`` used for the output layers and the LSTM gates. Each block keeps its convolution in the
attribute ``conv`` so that checkpoint keys read ``<block>.conv.weight`` (see ``official.py``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mmsf.ops import cpu_kernels

LEAKY_SLOPE = 0.1


class ConvAct(nn.Module):
    """Conv2d (+ LeakyReLU): ``(B, in_channels, H, W) -> (B, out_channels, H/stride, W/stride)``."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        kernel_size: int = 3,
        stride: int = 1,
        negative_slope: float | None = LEAKY_SLOPE,
    ) -> None:
        super().__init__()
        self.conv = nn.Conv2d(
            in_channels, out_channels, kernel_size, stride=stride, padding=(kernel_size - 1) // 2, bias=True
        )
        self.negative_slope = negative_slope

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv_act(x)

    def conv_act(self, x: torch.Tensor) -> torch.Tensor:
        """The convolution and its activation (all of ``forward`` but ``UpConv``'s upsampling)."""
        dtype = None if self.training else fused_conv_dtype(x, self.conv)
        if dtype is not None and self.negative_slope is not None:
            # CPU inference: oneDNN applies the LeakyReLU inside the convolution (no second pass over the
            # map; float32 results are the same bits).
            weight, bias = self._weights_in(dtype)
            c = self.conv
            return torch.ops.mkldnn._convolution_pointwise(
                x.to(dtype), weight, bias, list(c.padding), list(c.stride), list(c.dilation), c.groups,
                "leaky_relu", [self.negative_slope], "")
        x = self.conv(x)
        if self.negative_slope is not None:
            # In place: the conv output is not needed by autograd, and LeakyReLU's backward (positive
            # slope) works from its result.
            x = F.leaky_relu(x, self.negative_slope, inplace=True)
        return x

    def _weights_in(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """The weights in ``dtype``, cast once and reused until they change (as autocast's cast cache)."""
        w, b = self.conv.weight, self.conv.bias
        if w.is_inference() or b.is_inference():  # no version counter to tell a change: cast every call
            return w.to(dtype), b.to(dtype)
        key = (dtype, w.data_ptr(), w._version, b.data_ptr(), b._version)
        cached = getattr(self, "_cast_weights", None)
        if cached is None or cached[0] != key:
            cached = (key, w.detach().to(dtype), b.detach().to(dtype))
            self._cast_weights = cached
        return cached[1], cached[2]


# oneDNN's convolution with a fused activation (the operator torch's inductor emits; private, so guarded).
_ONEDNN_FUSED_CONV = (torch.backends.mkldnn.is_available()
                      and hasattr(torch.ops.mkldnn, "_convolution_pointwise"))


def fused_conv_dtype(x: torch.Tensor, conv: nn.Conv2d) -> torch.dtype | None:
    """The dtype a CPU inference convolution runs in (autocast's, else the input's) where oneDNN's fused
    convolution serves it, else None (autograd, CUDA, no oneDNN, not ``cpu_kernels.allowed()``)."""
    if not (_ONEDNN_FUSED_CONV and x.device.type == "cpu" and cpu_kernels.allowed()):
        return None
    if torch.is_grad_enabled() and (x.requires_grad or conv.weight.requires_grad):
        return None
    dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
    return dtype if dtype in (torch.float32, torch.bfloat16) else None


class UpConv(ConvAct):
    """Learned x2 upsampling of decoder features: nearest x2, then ``ConvAct`` (released
    models/modules_sceneflow.py, upconv)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv_act(F.interpolate(x, scale_factor=2, mode="nearest"))


def initialize_msra(module: nn.Module) -> None:
    """Kaiming-normal weights, zero biases for every Conv2d / ConvTranspose2d, as released
    (models/modules_sceneflow.py, initialize_msra)."""
    for layer in module.modules():
        if isinstance(layer, nn.Conv2d | nn.ConvTranspose2d):
            nn.init.kaiming_normal_(layer.weight)
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)


def resize_as(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize ``(B, C, h, w) -> (B, C, *size)`` with align_corners=True and no value scaling.

    This is the released ``interpolate2d_as``; resizing to the same size is the identity, so it is skipped.
    """
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=True)
