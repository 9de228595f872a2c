"""Iteration-based learning-rate schedule and the gradient-detach window.

The paper (supplementary, "Implementation Details") states the schedule in iterations: self-supervised
training for 400k steps at 2e-4, halved at 150k, 250k, 300k and 350k; semi-supervised fine-tuning for
45k steps at 4e-5, halved at 10k, 20k, 30k, 35k and 40k. The released code steps a MultiStepLR once
per *epoch* (milestones [23, 39, 47, 54] of 62 epochs of 6,330 clips, i.e. halvings at ~145.6k,
246.9k, 297.5k, 341.8k of ~392k steps). We follow the paper and step once per *iteration*, which
also keeps the schedule independent of how many clips a data epoch holds.

The scene-flow loss's gradient into disparity is detached "for the first 2 epochs"; an epoch of
the KITTI split is 6,330 five-frame clips, so the window is ``2 * 6330 = 12,660`` steps.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence

import torch

# released datasets/kitti_raw_multiframe.py, KITTI_Raw_Multi
KITTI_EPOCH_CLIPS = 6330  # clips per epoch of the 25-drive KITTI train split
KITTI_DETACH_STEPS = 2 * KITTI_EPOCH_CLIPS  # 12,660

PAPER_SELFSUP_STEPS = 400_000
PAPER_SELFSUP_MILESTONES = (150_000, 250_000, 300_000, 350_000)
PAPER_FINETUNE_STEPS = 45_000
PAPER_FINETUNE_MILESTONES = (10_000, 20_000, 30_000, 35_000, 40_000)


def check_milestones(*, milestones: Sequence[int], total_steps: int, where: str = "schedule") -> None:
    """Raise ValueError unless milestones are strictly increasing, positive and below total_steps."""
    prefix = f"{where}: " if where else ""
    if total_steps <= 0:
        raise ValueError(f"{prefix}total_steps must be positive, got {total_steps}")
    ms = list(milestones)
    if any(m <= 0 for m in ms) or any(b <= a for a, b in zip(ms, ms[1:])):
        raise ValueError(f"{prefix}milestones must be positive and strictly increasing, got {ms}")
    if ms and ms[-1] >= total_steps:
        raise ValueError(f"{prefix}milestone {ms[-1]} is not below total_steps {total_steps}")


def warmup_factor(step: int, warmup_steps: int) -> float:
    """Linear warm-up: (step + 1) / warmup_steps for the first ``warmup_steps`` updates, then 1."""
    return 1.0 if step >= warmup_steps else (step + 1) / warmup_steps


def learning_rate_at(*, step: int, base_lr: float, milestones: Sequence[int], gamma: float,
                     warmup_steps: int = 0) -> float:
    """Learning rate used for the optimizer update of iteration ``step`` (0-based).

    ``base_lr * gamma ** k`` with k = number of milestones <= step, so a milestone of 150k means the
    update of step 150,000 (the 150,001st) is the first one at the reduced rate; times the linear
    warm-up factor (``warmup_factor``) when ``warmup_steps`` > 0 (not in the paper).
    """
    return base_lr * gamma ** bisect.bisect_right(list(milestones), step) * warmup_factor(step, warmup_steps)


def build_scheduler(
    optimizer: torch.optim.Optimizer, *, milestones: Sequence[int], gamma: float, warmup_steps: int = 0
) -> torch.optim.lr_scheduler.LRScheduler:
    """The per-iteration schedule (call ``scheduler.step()`` after each ``optimizer.step()``): MultiStepLR
    (the paper's), or with ``warmup_steps`` > 0 the same milestones behind a linear warm-up (LambdaLR)."""
    if warmup_steps <= 0:
        return torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=list(milestones), gamma=gamma)
    ms = list(milestones)
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: gamma ** bisect.bisect_right(ms, step) * warmup_factor(step, warmup_steps))


def detach_disparity_at(*, step: int, detach_steps: int) -> bool:
    """Whether the scene-flow loss sees a detached disparity at iteration ``step`` (0-based)."""
    return step < detach_steps
