"""The convention camera of training in the wild (Multi-Mono-SF supplementary, "Self-Supervised Learning
in the Wild").

A model built with ``disparity_normalization`` (preset ``wild``) layer-normalises its disparity logit per
image, so its disparity is on a fixed, normalised scale. The scene-flow terms of the self-supervised loss
use that disparity with a convention camera: the videos' *assumed* one (f = 700 px at the video's
resolution, centre principal point, 0.54 m: what ``mmsf curate-wsvd`` writes, released) or, with the builder
option ``convention_focal_per_width`` c, f = c W at any resolution (``with_convention_camera``), so depth
and scene flow are in one shared, arbitrary unit: **up to scale** — an unknown factor per image, the same
for depth and scene flow, which leaves the optical flow they induce unchanged.

``is_up_to_scale`` tells inference whether a model or checkpoint follows this convention,
``inference_camera`` / ``convention_intrinsics`` give the camera to feed it, and ``UP_TO_SCALE_NOTE``
is the sentence to put in its output.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np
import torch
from torch import nn

from mmsf.data.loading.batch import ClipBatch
from mmsf.models.builder import PRESETS
from mmsf.models.checkpoint import CheckpointRecord, read_record

CONVENTION_FOCAL_PX = 700.0  # mmsf.data.wsvd.filters.CurationConfig.focal_px: the curated shards' assumed f
CONVENTION_BASELINE_M = 0.54  # CurationConfig.baseline_m (KITTI's)
UP_TO_SCALE_NOTE = ("depth and scene flow are up to scale: this model was trained on stereo videos of "
                    "unknown calibration, so its depth and scene flow share one unknown factor per image "
                    "(their ratios and the optical flow they induce are meaningful; metres are not)")


def _option(model_or_spec: Any, key: str, caller: str) -> Any:
    """Builder option ``key`` of a model (or its ``spec`` dict, its ``CheckpointRecord`` or a checkpoint
    path); a model carries it as an attribute."""
    if isinstance(model_or_spec, (str, os.PathLike)):
        model_or_spec = read_record(model_or_spec)
    if isinstance(model_or_spec, CheckpointRecord):
        model_or_spec = model_or_spec.spec
    if isinstance(model_or_spec, nn.Module):
        model_or_spec = getattr(model_or_spec, "module", model_or_spec)  # DDP
        return getattr(model_or_spec, key, PRESETS["mmsf"][key])
    if isinstance(model_or_spec, dict) and "preset" in model_or_spec:
        preset = PRESETS.get(model_or_spec["preset"], PRESETS["mmsf"])
        overrides = model_or_spec.get("overrides", {}) or {}
        return overrides.get(key, preset.get(key, PRESETS["mmsf"][key]))
    raise TypeError(f"{caller}: expected a model, a spec dict, a checkpoint record or path, got "
                    f"{type(model_or_spec).__name__}")


def is_up_to_scale(model_or_spec: Any) -> bool:
    """True for a model (or its ``spec`` dict, its ``CheckpointRecord`` or a checkpoint path) whose
    disparity is normalised."""
    return bool(_option(model_or_spec, "disparity_normalization", "is_up_to_scale"))


def convention_focal_per_width(model_or_spec: Any) -> float | None:
    """f / W of the camera an up-to-scale model was trained with (builder option
    ``convention_focal_per_width``), or None: the data's camera, f = 700 px for curated shards."""
    if not is_up_to_scale(model_or_spec):
        return None
    value = _option(model_or_spec, "convention_focal_per_width", "convention_focal_per_width")
    return None if value is None else float(value)


def convention_intrinsics(*, height: int, width: int, focal_per_width: float | None = None) -> np.ndarray:
    """K (3, 3) float64 at (height, width) of the convention camera, principal point at the centre
    (W/2, H/2): f = ``focal_per_width`` x W, or (None) the curated shards' assumed f = 700 px, as
    ``mmsf.data.wsvd.curate.assumed_intrinsics``."""
    f = CONVENTION_FOCAL_PX if focal_per_width is None else focal_per_width * width
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], dtype=np.float64)


def inference_camera(model: Any, *, image_hw: tuple[int, int]) -> np.ndarray | None:
    """The camera ``mmsf infer`` must give ``model`` on images of ``image_hw`` = (H, W): the convention
    camera for an up-to-scale model (its depth and scene flow were learnt with it, whatever the real
    camera), None for a metric model (infer then resolves --intrinsics / --calib / its default)."""
    if not is_up_to_scale(model):
        return None
    return convention_intrinsics(height=int(image_hw[0]), width=int(image_hw[1]),
                                 focal_per_width=convention_focal_per_width(model))


def with_convention_camera(model: nn.Module, batch: ClipBatch) -> ClipBatch:
    """``batch`` as a model with ``convention_focal_per_width`` c trains on it: f_x = f_y = c W at the
    batch's width, principal points kept (crops and flips move them as the loader computed); the batch
    unchanged for any other model. Idempotent."""
    c = convention_focal_per_width(model)
    if c is None:
        return batch
    f = c * batch.left.shape[-1]

    def focal(k: torch.Tensor) -> torch.Tensor:
        k = k.clone()
        k[:, 0, 0] = f
        k[:, 1, 1] = f
        return k

    return dataclasses.replace(batch, k_left=focal(batch.k_left), k_right=focal(batch.k_right))
