"""The memory layout of feature maps: channels-last (bf16 inference, CUDA training) or contiguous."""

from __future__ import annotations

import torch


def memory_format_of(x: torch.Tensor) -> torch.memory_format:
    """``torch.channels_last`` for a 4-D map stored channels-last (and not also plainly contiguous, as a
    map with one channel or one pixel is), else ``torch.contiguous_format``."""
    channels_last = (x.ndim == 4 and not x.is_contiguous()
                     and x.is_contiguous(memory_format=torch.channels_last))
    return torch.channels_last if channels_last else torch.contiguous_format
