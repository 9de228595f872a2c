"""One builder for every model variant; the presets hold the paper's numbers (paper §3; released
models/model_monosceneflow.py).

``build_model(preset, **overrides)`` turns a preset (a dict of keyword values) into modules. Presets:

* ``mmsf`` (default) — Multi-Mono-SF with the released code's quirks fixed:
  the splat flow is rescaled to each level's pixel units; one cell state per direction; the hidden-state
  validity is a fixed cosine-similarity threshold (0.5) instead of the released 1x1 conv, which never
  trains (its hard threshold blocks all gradients) and so keeps or drops pixels by the sign of a random
  weight; the disocclusion reset counts per sample instead of over the batch; the never-used level-0
  LSTM / cell-init / validity weights are not created; flipped runs (the right view in training, flip
  post-processing) mirror the principal point exactly (cx' = W - 1 - cx, released: W - cx).
* ``official`` — every quirk of the released code, weight-compatible with its checkpoints
  (``mmsf import-official``); 7,536,920 parameters.
* ``wild`` — ``mmsf`` with ``disparity_normalization``: training on stereo videos of unknown focal length
  and baseline (supplementary "Self-Supervised Learning in the Wild"; ``mmsf.wild``). Its
  disparity, depth and scene flow are up to scale; same weights as ``mmsf`` (``--init`` from it works).
* ``constant`` — not a network: the reference predictor (``disparity=<fraction of width>``, zero
  scene flow) that evaluation compares every trained model against.
* ablations of paper Table 5: ``baseline_2frame`` (2 frames, no LSTM, one cost volume per direction),
  ``three_frame_no_lstm``, ``lstm_no_warp``, ``lstm_backward_warp`` (previous states backward-warped with
  the current step's backward scene flow of the previous level); all built on ``mmsf``'s fixes.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
from torch import nn

from mmsf.geometry import KITTI_BASELINE
from mmsf.models.constant import ConstantSceneFlow
from mmsf.models.convlstm import ConvLSTMCell
from mmsf.models.decoder import SceneFlowDecoder
from mmsf.models.encoder import FeaturePyramidEncoder
from mmsf.models.layers import UpConv, initialize_msra
from mmsf.models.network import MultiFrameSceneFlow, TwoFrameSceneFlow
from mmsf.models.warping import StatePropagation

_PAPER = {
    "frames_per_step": 3,  # 3: triplets (t-1, t, t+1); 2: the two-frame baseline
    "encoder_channels": (32, 64, 96, 128, 192),  # 5 levels, 1/2 .. 1/32
    "num_levels": 4,  # decoded levels 1/32 .. 1/4 (output_level 3)
    "max_displacement": 4,  # 9x9 = 81 correlation channels at every level
    "trunk_channels": (128, 128, 96),  # shared decoder trunk
    "head_channels": (64, 32),  # per-head layers before the 3/1-channel output
    "disparity_scale": 0.3,  # disparity = sigmoid(logit) * 0.3 (fraction of width)
    "baseline": KITTI_BASELINE,  # metres; as released, the KITTI value is hard-wired in the geometry
    "lstm": True,  # ConvLSTM at levels 1..L-1 (never at the coarsest level)
    "propagation": "forward",  # previous-state alignment: forward (splatting) | backward | none
    "validity": "cosine",  # hidden-state validity: cosine | learned (released 1x1 conv) | none
    "validity_threshold": 0.5,
    "scale_splat_flow": True,  # rescale the splat flow to the level (released: False)
    "shared_cell_state": False,  # one cell for both directions (released: True)
    "reset_scope": "sample",  # disocclusion reset counted per sample (released: batch)
    "splat_metric_scale": 20.0,  # softmax-splat metric = 20 * (disparity - 0.4)
    "splat_metric_offset": 0.4,
    "keep_unused_lstm": False,  # create the never-used level-0 LSTM (released: True)
    "released_flip_intrinsics": False,  # flipped runs mirror cx to W - cx (released) instead of W - 1 - cx
    # Training in the wild (supplementary; released --calculate_disparity_scale): layer-normalised
    # disparity logits, so disparity, depth and scene flow are up to an unknown scale (mmsf.wild).
    "disparity_normalization": False,
    # What the normalisation removes per image: "layer" (released nn.LayerNorm) the logit's mean and
    # spread; "mean" (not in the paper, docs/deviations.md) its mean only, the per-image shift of the
    # log-disparity that an unknown focal length x baseline causes, keeping the spread (the scene's depth
    # contrast) that a model initialised without the normalisation learnt.
    "disparity_normalization_mode": "layer",
    # The camera an up-to-scale model is trained and run with, as f / W at whatever resolution it sees
    # (principal point as given, square pixels); None: the data's camera, for curated shards their
    # assumed f = 700 px at the video's resolution (released datasets/wsvd.py). Not in the paper
    # (docs/deviations.md): 700 px is 0.36-0.55 W on the released code's 1280-1920 px web videos, but 7.3 W
    # on 96 px ones, a field of view of 8 degrees, under which the synthetic recipe learnt no optical flow.
    "convention_focal_per_width": None,
    # Not in the paper (docs/deviations.md): the scene-flow output layer of every decoder starts with
    # its MSRA weights times this factor (1.0: the released initialisation). The untrained network's
    # flow is 4.7x the ground truth's length at 64x208 input, and a self-supervised run can overshoot
    # from there (911x by step 150) and never recover; 0.1 starts it below the true motion.
    "sceneflow_init_scale": 1.0,
}

PRESETS: dict[str, dict[str, Any]] = {
    "mmsf": dict(_PAPER),
    "official": dict(_PAPER, validity="learned", scale_splat_flow=False, shared_cell_state=True,
                     reset_scope="batch", keep_unused_lstm=True, released_flip_intrinsics=True),
    "baseline_2frame": dict(_PAPER, frames_per_step=2, lstm=False),
    "three_frame_no_lstm": dict(_PAPER, lstm=False),
    "lstm_no_warp": dict(_PAPER, propagation="none", validity="none"),
    "lstm_backward_warp": dict(_PAPER, propagation="backward", validity="none"),
    "wild": dict(_PAPER, disparity_normalization=True),
}


# The type of every preset value, checked for the presets and every override (a YAML `.nan`, a string
# channel count or a fractional displacement would otherwise train a NaN model or fail deep in a module).
_INTS = {"frames_per_step", "num_levels", "max_displacement"}
_CHANNELS = {"encoder_channels", "trunk_channels", "head_channels"}
_POSITIVE = {"disparity_scale", "baseline", "sceneflow_init_scale", "splat_metric_scale"}
_FINITE = {"validity_threshold", "splat_metric_offset"}
_BOOLS = {"lstm", "scale_splat_flow", "shared_cell_state", "keep_unused_lstm", "released_flip_intrinsics",
          "disparity_normalization"}
_CHOICES = {"propagation": ("forward", "backward", "none"), "validity": ("cosine", "learned", "none"),
            "reset_scope": ("sample", "batch"), "disparity_normalization_mode": ("layer", "mean")}


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_finite(value: Any) -> bool:
    return (_is_int(value) or isinstance(value, float)) and math.isfinite(value)


def _value_problem(key: str, value: Any) -> str | None:
    """What is wrong with ``value`` for the model option ``key`` (None: nothing)."""
    if key in _INTS and not (_is_int(value) and value >= 0):
        return "an integer >= 0"
    if key in _CHANNELS and not (isinstance(value, list | tuple) and value
                                 and all(_is_int(c) and c > 0 for c in value)):
        return "a non-empty list of positive integers (channel counts)"
    if key in _POSITIVE and not (_is_finite(value) and value > 0):
        return "a finite number > 0"
    if key in _FINITE and not _is_finite(value):
        return "a finite number"
    if key in _BOOLS and not isinstance(value, bool):
        return "true or false"
    if key in _CHOICES and value not in _CHOICES[key]:
        return f"one of {list(_CHOICES[key])}"
    return None  # convention_focal_per_width: checked with disparity_normalization in resolve_preset


def check_model_values(values: dict[str, Any], *, where: str = "model option") -> None:
    """Raise ValueError naming the first key of ``values`` whose value has the wrong type or range."""
    for key, value in values.items():
        problem = _value_problem(key, value)
        if problem is not None:
            raise ValueError(f"{where} {key} must be {problem}, got {value!r}")


def resolve_preset(preset: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The preset's values with ``overrides`` applied; unknown presets or keys raise ValueError."""
    if preset not in PRESETS:
        raise ValueError(f"unknown model preset {preset!r}; choose one of {sorted(PRESETS)}")
    values = copy.deepcopy(PRESETS[preset])
    unknown = sorted(set(overrides) - set(values))
    if unknown:
        raise ValueError(f"unknown model option(s) {unknown} for preset {preset!r}; valid: {sorted(values)}")
    check_model_values(overrides, where="overrides:")
    for key, value in overrides.items():
        values[key] = tuple(value) if isinstance(values[key], tuple) else value
    if values["frames_per_step"] not in (2, 3):
        raise ValueError(f"frames_per_step must be 2 or 3, got {values['frames_per_step']}")
    if values["frames_per_step"] == 2 and values["lstm"]:
        raise ValueError("the two-frame model has no LSTM (set lstm=False)")
    focal = values["convention_focal_per_width"]
    if focal is not None and not (values["disparity_normalization"] and _is_finite(focal) and focal > 0):
        raise ValueError(f"convention_focal_per_width must be None or > 0 (finite), and only with "
                         f"disparity_normalization (an up-to-scale model), got {focal!r}")
    depth = len(values["encoder_channels"])
    if not 2 <= values["num_levels"] < depth:
        raise ValueError(f"num_levels must be in [2, {depth}), got {values['num_levels']}")
    return values


def _decoder_in_channels(v: dict[str, Any], level_channels: int, level: int) -> int:
    corr = (2 * v["max_displacement"] + 1) ** 2
    num_volumes = 2 if v["frames_per_step"] == 3 else 1
    if level == 0:
        return level_channels + num_volumes * corr
    # + upsampled feature, own scene flow, (three-frame: the other direction's flow), disparity
    return level_channels + v["trunk_channels"][-1] + num_volumes * corr + 3 * num_volumes + 1


def _decoder(v: dict[str, Any], level_channels: int, level: int) -> SceneFlowDecoder:
    feature = v["trunk_channels"][-1]
    recurrent = v["lstm"] and level > 0
    lstm = propagation = None
    if recurrent or (v["lstm"] and v["keep_unused_lstm"]):
        lstm = ConvLSTMCell(input_channels=feature, hidden_channels=feature)
        propagation = StatePropagation(
            mode=v["propagation"], validity=v["validity"], validity_threshold=v["validity_threshold"],
            scale_flow=v["scale_splat_flow"], reset_scope=v["reset_scope"],
            metric_scale=v["splat_metric_scale"], metric_offset=v["splat_metric_offset"])
    return SceneFlowDecoder(
        in_channels=_decoder_in_channels(v, level_channels, level), trunk_channels=v["trunk_channels"],
        head_channels=v["head_channels"], lstm=lstm, propagation=propagation, recurrent=recurrent)


def build_model(preset: str = "mmsf", **overrides: Any) -> nn.Module:
    """Build a network from ``preset`` with keyword ``overrides`` of its values (see ``PRESETS``).

    The result carries ``model.spec = {"preset": preset, "overrides": overrides}``, from which
    ``mmsf.models.checkpoint.load_checkpoint`` rebuilds it.
    """
    if preset == "constant":
        # The reference predictor (not a paper network): median disparity everywhere, zero scene flow.
        model = ConstantSceneFlow(**overrides)
        model.spec = {"preset": preset, "overrides": dict(overrides)}
        return model
    v = resolve_preset(preset, overrides)
    encoder = FeaturePyramidEncoder(channels=v["encoder_channels"])
    level_channels = v["encoder_channels"][::-1][: v["num_levels"]]
    decoders = nn.ModuleList(_decoder(v, c, level) for level, c in enumerate(level_channels))
    feature = v["trunk_channels"][-1]
    upconvs = nn.ModuleList(UpConv(feature, feature) for _ in range(v["num_levels"] - 1))
    common = dict(encoder=encoder, decoders=decoders, upconvs=upconvs, max_displacement=v["max_displacement"],
                  disparity_scale=v["disparity_scale"], baseline=v["baseline"],
                  released_flip_intrinsics=v["released_flip_intrinsics"],
                  disparity_normalization=v["disparity_normalization"],
                  disparity_normalization_mode=v["disparity_normalization_mode"])
    if v["frames_per_step"] == 2:
        model = TwoFrameSceneFlow(**common)
    else:
        model = MultiFrameSceneFlow(shared_cell_state=v["shared_cell_state"], **common)
    model.convention_focal_per_width = v["convention_focal_per_width"]  # mmsf.wild.camera
    initialize_msra(model)
    if v["sceneflow_init_scale"] != 1.0:
        with torch.no_grad():
            for decoder in decoders:
                decoder.sceneflow_head[-1].conv.weight.mul_(v["sceneflow_init_scale"])
    model.spec = {"preset": preset, "overrides": {k: list(x) if isinstance(x, tuple) else x
                                                  for k, x in overrides.items()}}
    return model
