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


def median(values) -> float:
    """The middle of ``values`` (the upper middle of an even count)."""
    values = sorted(values)
    return values[len(values) // 2]


def print_speedups(rounds: list[dict[str, float]], *, reference: str, others, kinds) -> None:
    """For each precision of ``others`` and each kind: the median over ``rounds`` of the per-round ratio
    ``reference`` time / its time (the round entries are keyed ``"<precision> <kind>"``)."""
    for p in others:
        for kind in kinds:
            ratio = median(r[f"{reference} {kind}"] / r[f"{p} {kind}"] for r in rounds)
            print(f"speed-up {p} / {reference}, {kind}: {ratio:.2f}x (median of per-round ratios)")
