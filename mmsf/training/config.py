"""Experiment configs for self-supervised training and semi-supervised fine-tuning.

Frozen dataclasses loaded strictly from ``configs/experiments/*.yaml`` by ``mmsf.config.load_config``.
Hyperparameters live here; run-level values (shard directories, output directory, device,
``--max-steps``) come from the command line and are not part of the experiment.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from mmsf.data.loading.config import LoaderConfig
from mmsf.losses import FinetuneLossConfig, SelfSupLossConfig
from mmsf.models.builder import resolve_preset
from mmsf.training.schedule import check_milestones


@dataclass(frozen=True)
class ModelConfig:
    """``build_model(preset, **overrides)``."""

    preset: str = "mmsf"
    overrides: dict[str, Any] = field(default_factory=dict)
    # A model with the disparity normalisation (preset ``wild``) initialised (--init) from one without it:
    # the normalised logit gets the initialising model's per-level logit std and mean, measured on this
    # many training clips (mmsf.wild.logit_calibration.logit_statistics / set_normalization); 0 = the
    # released (1, 0).
    normalization_calibration_clips: int = 16

    def __post_init__(self) -> None:
        if self.preset != "constant":  # the reference predictor has no preset values to check
            resolve_preset(self.preset, self.overrides)  # unknown presets, options, bad values: at load
        if self.normalization_calibration_clips < 0:
            raise ValueError(f"model.normalization_calibration_clips must be >= 0, "
                             f"got {self.normalization_calibration_clips}")


@dataclass(frozen=True)
class OptimizerConfig:
    """Adam; the paper uses torch's defaults and no weight decay ("we found that it harms the accuracy")."""

    lr: float = 2e-4
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.0

    def __post_init__(self) -> None:
        _require(self.lr, "lr", positive=True)
        _require(self.eps, "eps", positive=True)
        _require(self.weight_decay, "weight_decay")
        for i, beta in enumerate(self.betas):
            if not (math.isfinite(beta) and 0 <= beta < 1):
                raise ValueError(f"betas[{i}] must lie in [0, 1), got {beta}")


@dataclass(frozen=True)
class ScheduleConfig:
    """Iteration-based MultiStep schedule: lr * gamma ** (number of milestones <= step)."""

    total_steps: int
    milestones: tuple[int, ...]
    gamma: float = 0.5
    # Not in the paper (docs/deviations.md): linear warm-up of the rate over the first N updates.
    warmup_steps: int = 0

    def __post_init__(self) -> None:
        check_milestones(milestones=self.milestones, total_steps=self.total_steps, where="")
        if not 0 <= self.warmup_steps < self.total_steps:
            raise ValueError(f"warmup_steps must be in [0, total_steps), got {self.warmup_steps}")
        if not (math.isfinite(self.gamma) and 0 < self.gamma <= 1):
            raise ValueError(f"gamma must lie in (0, 1] (the rate is multiplied by it at each milestone), "
                             f"got {self.gamma}")


@dataclass(frozen=True)
class RunConfig:
    """Intervals (in optimizer steps) and runtime switches."""

    seed: int = 1  # model initialisation (the data seeds are in the loader configs)
    log_interval: int = 50  # scalars to TensorBoard / train_log.jsonl
    ckpt_interval: int = 1000  # checkpoints/latest.ckpt; a kill loses at most this many steps
    val_interval: int = 5000  # validation, best.ckpt (0 = validate only at the end)
    val_clips: int | None = None  # validate on at most this many clips per rank (None = all)
    image_every: int = 1000  # disparity / flow pictures to TensorBoard (0 = never)
    # bf16 autocast (true) or fp32 (false); None = auto (mmsf.utils.precision): bf16 on CUDA and on CPUs
    # with native bf16 (avx512_bf16 / amx_bf16), fp32 elsewhere
    amp: bool | None = None
    channels_last: bool | None = None  # None = on with CUDA, off on CPU
    # learning curve (mmsf.training.learning_curve; needs `mmsf train --eval-shards`): the devkit
    # metrics on the first eval_images KITTI 2015-style images at step 0 and every eval_every steps
    eval_every: int = 0  # 0 = no learning curve
    eval_images: int = 8
    eval_diagnostics: bool = True  # also the middle / first steps when the shards hold frames 07..13

    def __post_init__(self) -> None:
        for name in ("log_interval", "ckpt_interval", "eval_images"):
            if getattr(self, name) <= 0:
                raise ValueError(f"run.{name} must be positive, got {getattr(self, name)}")
        for name in ("val_interval", "image_every", "eval_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"run.{name} must be >= 0, got {getattr(self, name)}")
        if self.val_clips is not None and self.val_clips < 1:
            raise ValueError(f"run.val_clips must be >= 1 or null, got {self.val_clips}")


def _require(value: float, name: str, *, positive: bool = False) -> None:
    """A finite number, > 0 (``positive``) or >= 0; the error names the key."""
    ok = math.isfinite(value) and (value > 0 if positive else value >= 0)
    if not ok:
        raise ValueError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, got {value}")


def check_loss_numbers(loss, where: str) -> None:
    """Every weight of a loss config (``*_weight``, ``scale_weights``) finite and >= 0 (one scale > 0),
    and its other numbers in range; the error names ``where.<key>``."""
    for f in dataclasses.fields(loss):
        value = getattr(loss, f.name)
        if f.name == "scale_weights":
            for i, w in enumerate(value):
                _require(w, f"{where}.scale_weights[{i}]")
            if not any(w > 0 for w in value):
                raise ValueError(f"{where}.scale_weights: at least one scale needs a weight > 0, got {value}")
        elif f.name.endswith("_weight") or f.name in ("smooth_beta", "census_border"):
            _require(value, f"{where}.{f.name}")
        elif f.name == "baseline":
            _require(value, f"{where}.baseline", positive=True)


def _check_experiment(cfg) -> None:
    if cfg.detach_steps < 0:
        raise ValueError(f"detach_steps must be >= 0, got {cfg.detach_steps}")
    check_loss_numbers(cfg.loss, "loss")
    if hasattr(cfg, "finetune_loss"):
        check_loss_numbers(cfg.finetune_loss, "finetune_loss")


@dataclass(frozen=True)
class ExperimentConfig:
    """Self-supervised training (``mmsf train``)."""

    model: ModelConfig
    train_data: LoaderConfig  # augmented, resampled raw clips
    val_data: LoaderConfig  # no augmentation, one pass over the validation drives
    loss: SelfSupLossConfig
    optimizer: OptimizerConfig
    schedule: ScheduleConfig
    detach_steps: int  # the sf loss sees a detached disparity for steps < detach_steps (paper: 2 epochs)
    run: RunConfig

    def __post_init__(self) -> None:
        _check_experiment(self)


@dataclass(frozen=True)
class FinetuneConfig:
    """Semi-supervised fine-tuning (``mmsf finetune``); the model comes from ``--init``.

    Iterations alternate: even steps draw a KITTI 2015 clip (with GT), odd steps a raw clip (released
    datasets/custom_batchsampler.py, CustomBatchSampler_Multi).
    """

    kitti_data: LoaderConfig  # KITTI 2015 clips with GT (no flip)
    raw_data: LoaderConfig  # raw clips (flip allowed)
    val_data: LoaderConfig | None  # KITTI 2015 validation ids with GT (stage 1); None = no validation
    loss: SelfSupLossConfig
    finetune_loss: FinetuneLossConfig
    optimizer: OptimizerConfig
    schedule: ScheduleConfig
    detach_steps: int  # 0 in the recipe: fine-tuning starts from a trained disparity decoder
    run: RunConfig

    def __post_init__(self) -> None:
        _check_experiment(self)
