"""The torch device a stage runs on, from its ``--device auto|cpu|cuda`` choice."""

from __future__ import annotations

import torch


def resolve_device(choice: str, *, local_rank: int | None = None) -> torch.device:
    """``auto`` -> CUDA if available else cpu; ``cpu``; ``cuda`` (must exist, else RuntimeError).

    ``local_rank`` (training, one process per GPU): ``cuda:<local_rank mod GPUs>``; None (evaluation,
    inference: one process): the current CUDA device, ``cuda``.
    """
    if choice not in ("auto", "cpu", "cuda"):
        raise ValueError(f"--device must be auto, cpu or cuda, got {choice!r}")
    if choice == "cpu" or (choice == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise RuntimeError("--device cuda was requested but torch.cuda.is_available() is False")
    if local_rank is None:
        return torch.device("cuda")
    return torch.device("cuda", local_rank % torch.cuda.device_count())
