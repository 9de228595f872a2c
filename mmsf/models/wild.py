"""Training in the wild: the network's convention on stereo videos of unknown calibration (Multi-Mono-SF
supplementary, "Self-Supervised Learning in the Wild"; the released ``--calculate_disparity_scale``).

A model built with ``disparity_normalization`` (preset ``wild``) layer-normalises its disparity logit per
image, so its disparity is on a fixed, normalised scale. The scene-flow terms of the self-supervised loss
use that disparity with a convention camera: the videos' *assumed* one (f = 700 px at the video's
resolution, centre principal point, 0.54 m: what ``mmsf curate-wsvd`` writes, released) or, with the builder
option ``convention_focal_per_width`` c, f = c W at any resolution (``with_convention_camera``), so depth
and scene flow are in one shared, arbitrary unit: **up to scale** — an unknown factor per image, the same
for depth and scene flow, which leaves the optical flow they induce unchanged. Only the disparity term sees
each pair's real scale, through d = a d_norm + b with a, b fitted by least squares
(``mmsf.losses.disparity_fit``) against a pseudo disparity: the horizontal part of the network's own left ->
right optical flow (``stereo_pseudo_disparity``, the released ``find_disparity_scale``) or, with
``loss.pseudo_disparity: sgbm``, block matching of the pair (``sgbm_pseudo_disparity``);
``loss.disparity_fit_mode: ratio`` fits a alone (b = 0). The model override ``disparity_normalization_mode:
mean`` normalises only the logit's mean (README "Deviations").

A model initialised from one trained without the normalisation would start far from it (measured: a
median-scaled abs rel of 0.31 becomes 0.56 by switching the layer norm on), so the normalised logit is
given a fixed per-level (std, mean) (``disparity_logit_affine``; (1, 0) is the released layer norm), and
``logit_statistics`` / ``set_normalization`` set it to the initialising model's logit statistics on the
training data (``mmsf train`` does, at ``--init``).

``is_up_to_scale`` tells inference whether a model or checkpoint follows this convention,
``inference_camera`` / ``convention_intrinsics`` give the camera to feed it, and ``UP_TO_SCALE_NOTE``
is the sentence to put in its output.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

from mmsf.data.loading.batch import ClipBatch
from mmsf.geometry import pixel_grid
from mmsf.losses.disparity_fit import MIN_PIXELS, DisparityFit, fit_disparity_ratio, fit_disparity_scale
from mmsf.losses.warp import sample
from mmsf.models.builder import PRESETS
from mmsf.models.checkpoint import CheckpointRecord, read_record
from mmsf.models.warping import sceneflow_to_optical_flow

CONVENTION_FOCAL_PX = 700.0  # mmsf.data.wsvd.filters.CurationConfig.focal_px: the curated shards' assumed f
CONVENTION_BASELINE_M = 0.54  # CurationConfig.baseline_m (KITTI's)
# released losses.py fb_consistency_mask: |f_lr + f_rl(x + f_lr)|^2 < 0.01 (|f_lr|^2 + |f_rl|^2) + 0.05
FB_ALPHA1, FB_ALPHA2 = 0.01, 0.05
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


def _fb_consistent(flow_ab: torch.Tensor, flow_ba: torch.Tensor) -> torch.Tensor:
    h, w = flow_ab.shape[-2:]
    back = sample(flow_ba, pixel_grid(h, w, device=flow_ab.device, dtype=flow_ab.dtype) + flow_ab)
    sq_diff = ((flow_ab + back) ** 2).sum(dim=1, keepdim=True)
    sq_sum = (flow_ab**2).sum(dim=1, keepdim=True) + (back**2).sum(dim=1, keepdim=True)
    return sq_diff < FB_ALPHA1 * sq_sum + FB_ALPHA2


@torch.no_grad()
def stereo_pseudo_disparity(model: nn.Module, left: torch.Tensor, right: torch.Tensor, k: torch.Tensor
                            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Pseudo disparity of each left image from the network's own stereo optical flow.

    left, right ``(N, 3, H, W)`` rectified pairs, k ``(N, 3, 3)`` at (H, W). The stereo pair is fed as a
    clip: (R, L, R) for the left -> right flow and (L, R, L) for right -> left (both directions of the
    triplet point to the other view and are averaged; the two-frame model gets (L, R) and (R, L)); the
    scene flow is projected to optical flow with the network's own disparity, the vertical part is
    dropped (released ``compute_disparity_scale``). Returns (pseudo disparity ``(N, 1, H, W)`` as a
    fraction of the width = -flow_x / W, valid ``(N, 1, H, W)`` bool: forward-backward consistent with
    the released thresholds and positive).
    """
    n, w = left.shape[0], left.shape[-1]
    if getattr(model, "min_frames", 3) == 2:
        clips = torch.cat([torch.stack([left, right], 1), torch.stack([right, left], 1)])
    else:
        clips = torch.cat([torch.stack([right, left, right], 1), torch.stack([left, right, left], 1)])
    kk = torch.cat([k, k]).to(left.dtype)
    out = model(clips, kk)
    disp = out.disparity[0][:, 0].float()
    baseline = getattr(model, "baseline", CONVENTION_BASELINE_M)
    flow = sceneflow_to_optical_flow(out.sceneflow_forward[0][:, 0].float(), disp, kk.float(),
                                     baseline=baseline)
    if getattr(model, "min_frames", 3) != 2:
        flow_b = sceneflow_to_optical_flow(out.sceneflow_backward[0][:, 0].float(), disp, kk.float(),
                                           baseline=baseline)
        flow = (flow + flow_b) / 2
    flow = torch.cat([flow[:, :1], torch.zeros_like(flow[:, 1:])], dim=1)  # horizontal part only
    lr, rl = flow[:n], flow[n:]
    pseudo = -lr[:, :1] / w
    valid = _fb_consistent(lr, rl) & (pseudo > 0)
    return pseudo, valid


SGBM_MAX_DISPARITY = 0.15  # search range as a fraction of the width (web stereo: a few % of it)
SGBM_BLOCK = 5


def sgbm_pseudo_disparity(left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pseudo disparity of each left image by semi-global block matching (OpenCV ``StereoSGBM``, Hirschmueller
    PAMI 2008) of the rectified pair, on the grey images: the same quantity as
    ``stereo_pseudo_disparity`` (the horizontal correspondence between the two views), measured instead
    of predicted (``loss.pseudo_disparity: sgbm``, README "Deviations").

    left, right ``(N, 3, H, W)`` in [0, 1]. Search range 0 .. ``SGBM_MAX_DISPARITY`` W (at least 16 px),
    sub-pixel (1/16), with OpenCV's uniqueness and left-right checks. Returns (pseudo disparity ``(N, 1,
    H, W)`` as a fraction of the width, valid ``(N, 1, H, W)`` bool: matched and positive) on left's device.
    Runs on the CPU (a GPU batch is copied there and back: a few stereo pairs per step).
    """
    if left.shape != right.shape or left.ndim != 4 or left.shape[1] != 3:
        raise ValueError(f"sgbm_pseudo_disparity: left and right must be (N, 3, H, W) of one shape, got "
                         f"{tuple(left.shape)} and {tuple(right.shape)}")
    n, _, h, w = left.shape
    num = 16 * max(1, math.ceil(SGBM_MAX_DISPARITY * w / 16))
    area = SGBM_BLOCK * SGBM_BLOCK
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=SGBM_BLOCK, P1=8 * area,
                                    P2=32 * area, disp12MaxDiff=1, uniquenessRatio=10,
                                    mode=cv2.STEREO_SGBM_MODE_HH)
    weights = torch.tensor([0.299, 0.587, 0.114], dtype=torch.float32).view(1, 3, 1, 1)

    def grey(images: torch.Tensor) -> np.ndarray:
        g = (images.detach().float().cpu() * weights).sum(1).mul(255.0).round().clamp(0, 255)
        return g.to(torch.uint8).numpy()

    gl, gr = grey(left), grey(right)
    disp = np.stack([matcher.compute(gl[i], gr[i]) for i in range(n)]).astype(np.float32) / 16.0
    disp = torch.from_numpy(disp)[:, None].to(left.device)
    return disp / w, disp > 0


@torch.no_grad()
def fit_batch_scale(model: nn.Module, *, left: torch.Tensor, right: torch.Tensor, k: torch.Tensor,
                    disparity: torch.Tensor, min_pixels: int = MIN_PIXELS,
                    pseudo_disparity: str = "network", mode: str = "affine") -> DisparityFit:
    """(a, b) per stereo pair: ``disparity (N, 1, h, w)`` (the network's normalised disparity of the left
    images, any scale of the output pyramid) against the pseudo disparity of ``left``/``right`` ``(N, 3,
    H, W)`` with ``k (N, 3, 3)``: the network's stereo flow (``"network"``) or block matching
    (``"sgbm"``); ``mode`` "affine" (least squares, the paper) or "ratio" (``fit_disparity_ratio``). Both
    as fractions of the width, so b is one too."""
    if mode not in ("affine", "ratio"):
        raise ValueError(f"fit_batch_scale: mode must be 'affine' or 'ratio', got {mode!r}")
    if pseudo_disparity == "network":
        pseudo, valid = stereo_pseudo_disparity(model, left, right, k)
    elif pseudo_disparity == "sgbm":
        pseudo, valid = sgbm_pseudo_disparity(left, right)
    else:
        raise ValueError(f"fit_batch_scale: pseudo_disparity must be 'network' or 'sgbm', got "
                         f"{pseudo_disparity!r}")
    x = disparity.detach().float()
    if x.shape[-2:] != pseudo.shape[-2:]:
        x = torch.nn.functional.interpolate(x, size=pseudo.shape[-2:], mode="bilinear", align_corners=True)
    fit = fit_disparity_scale if mode == "affine" else fit_disparity_ratio
    return fit(x.flatten(1), pseudo.flatten(1), valid.flatten(1), min_pixels=min_pixels)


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

