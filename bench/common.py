"""Helpers shared by the benchmark scripts (run as ``python bench/<name>.py``, so they import this
module as ``common`` from their own folder)."""

from __future__ import annotations

import torch


def parse_size(text: str) -> tuple[int, int]:
    """``"HxW"`` -> (H, W)."""
    h, w = text.lower().split("x")
    return int(h), int(w)


def sync(device: torch.device) -> None:
    """Wait for the device's queued work (timings of CUDA kernels); a no-op on the CPU."""
    if device.type == "cuda":
        torch.cuda.synchronize()
