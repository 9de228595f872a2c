"""The working precision of the splatting and warping ops under mixed precision."""

from __future__ import annotations

import torch


def at_least_float32(x: torch.Tensor) -> torch.Tensor:
    """``x`` in float32, or unchanged if already float32/float64 (keeps float64 for gradcheck)."""
    return x if x.dtype in (torch.float32, torch.float64) else x.float()
