"""Helpers shared by the study scripts (run as ``python studies/<name>.py``, so they import this module
as ``common`` from their own folder, as the benchmarks do with bench/common.py)."""

from __future__ import annotations


def parse_size(text: str) -> tuple[int, int]:
    """``"HxW"`` -> (H, W)."""
    h, w = text.lower().split("x")
    return int(h), int(w)
