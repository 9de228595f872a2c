"""Calibration of the normalised disparity logit of a ``wild`` model (training in the wild).

A model initialised from one trained without the normalisation would start far from it (measured: a
median-scaled abs rel of 0.31 becomes 0.56 by switching the layer norm on), so the normalised logit is
given a fixed per-level (std, mean) (``disparity_logit_affine``; (1, 0) is the released layer norm), and
``logit_statistics`` / ``set_normalization`` set it to the initialising model's logit statistics on the
training data (``mmsf train`` does, at ``--init``). The model override ``disparity_normalization_mode:
mean`` normalises only the logit's mean (docs/deviations.md).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn

LN_EPS = 1e-5  # F.layer_norm's default, as the released nn.LayerNorm


@contextlib.contextmanager
def _raw_logits(model: nn.Module, sink: list[list[torch.Tensor]]) -> Iterator[None]:
    """Within the block ``model`` runs without the normalisation (as the model it was initialised from)
    and appends each level's per-image (std, mean) of the disparity logit, ``(N, 2)``, to ``sink[lvl]``."""
    original = model._disparity

    def probe(logit: torch.Tensor, lvl: int) -> torch.Tensor:
        flat = logit.float().flatten(1)
        var, mean = torch.var_mean(flat, dim=1, unbiased=False)
        sink[lvl].append(torch.stack([torch.sqrt(var + LN_EPS), mean], dim=1))
        return original(logit, lvl)

    model.disparity_normalization = False
    model._disparity = probe
    try:
        yield
    finally:
        del model._disparity
        model.disparity_normalization = True


@torch.no_grad()
def logit_statistics(model: nn.Module, frames: torch.Tensor, k: torch.Tensor) -> dict[str, tuple[float, int]]:
    """Sums over the images of ``frames (B, T, 3, H, W)`` of each level's un-normalised logit std and mean
    (``"std/<lvl>"``, ``"mean/<lvl>"`` -> (sum, count); levels coarsest first), for ``set_normalization``."""
    if not getattr(model, "disparity_normalization", False):
        raise ValueError(f"{type(model).__name__} has no disparity normalisation to calibrate")
    sink: list[list[torch.Tensor]] = [[] for _ in range(len(model.decoders))]
    with _raw_logits(model, sink):
        model(frames, k)
    sums = {}
    for lvl, rows in enumerate(sink):
        stats = torch.cat(rows)
        sums[f"std/{lvl}"] = (float(stats[:, 0].sum()), stats.shape[0])
        sums[f"mean/{lvl}"] = (float(stats[:, 1].sum()), stats.shape[0])
    return sums


def set_normalization(model: nn.Module, means: dict[str, float]) -> torch.Tensor:
    """Give the normalised logit of every level the mean std and mean of ``means`` (``logit_statistics``
    averaged over images); returns the new ``disparity_logit_affine`` ``(levels, 2)``."""
    levels = len(model.decoders)
    missing = [f"{n}/{lvl}" for lvl in range(levels) for n in ("std", "mean") if f"{n}/{lvl}" not in means]
    if missing:
        raise ValueError(f"set_normalization: no statistics for {missing}")
    affine = torch.tensor([[means[f"std/{lvl}"], means[f"mean/{lvl}"]] for lvl in range(levels)])
    if not torch.isfinite(affine).all() or (affine[:, 0] <= 0).any():
        raise ValueError(f"set_normalization: the logit statistics are not usable: {affine.tolist()}")
    model.disparity_logit_affine.copy_(affine)
    return affine
