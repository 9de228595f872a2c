"""Runtime per time step, measured properly: warm-up runs, device synchronisation around each timed
call (CUDA kernels run asynchronously, so timing without ``torch.cuda.synchronize`` measures only the
launch), and the median of N repeats (robust to the occasional stall of a shared machine).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch


def synchronize(device: torch.device | str) -> None:
    """Wait for all queued work on ``device`` (no-op on CPU)."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    elif device.type == "mps":  # pragma: no cover - Apple GPUs only
        torch.mps.synchronize()


def measure_runtime(
    fn: Callable[[], object], *, device: torch.device | str, warmup: int = 3, repeats: int = 10
) -> dict:
    """Time ``fn()`` (already bound to its inputs) under ``torch.inference_mode``.

    Returns ``{"median_s", "mean_s", "min_s", "times_s", "warmup", "repeats", "device"}``.
    """
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats must be >= 1 and warmup >= 0, got {repeats}, {warmup}")
    times = []
    with torch.inference_mode():
        for _ in range(warmup):
            fn()
        synchronize(device)
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            synchronize(device)
            times.append(time.perf_counter() - start)
    return {
        "median_s": statistics.median(times),
        "mean_s": statistics.fmean(times),
        "min_s": min(times),
        "times_s": times,
        "warmup": warmup,
        "repeats": repeats,
        "device": str(device),
    }
