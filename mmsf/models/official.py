"""State-dict key mapping between the released Multi-Mono-SF checkpoints and the ``official`` preset.

Released keys (the state_dict of the released checkpoints/*.ckpt) are ``_model.`` + optional ``module.``
(DataParallel) + the released module names below; every block there is an ``nn.Sequential`` whose index 0 is
the Conv2d. Ours name the conv ``.conv`` inside a ``ConvAct``. The table is the complete correspondence, one
row per conv block.
"""

from __future__ import annotations

from typing import Any

import torch

NUM_ENCODER_LEVELS = 5
NUM_DECODER_LEVELS = 4

# (ours, released) conv-block prefixes; {i}: encoder level, {j}: layer, {l}: decoder level, {k}: upconv.
KEY_TABLE: tuple[tuple[str, str], ...] = (
    ("encoder.levels.{i}.{j}.conv", "feature_pyramid_extractor.convs.{i}.{j}.0"),
    ("decoders.{l}.trunk.{j3}.conv", "flow_estimators.{l}.convs.{j3}.0"),
    ("decoders.{l}.sceneflow_head.{j3}.conv", "flow_estimators.{l}.conv_sf.{j3}.0"),
    ("decoders.{l}.disparity_head.{j3}.conv", "flow_estimators.{l}.conv_d1.{j3}.0"),
    ("decoders.{l}.lstm.cell_init.conv", "flow_estimators.{l}.conv_c_init.0"),
    ("decoders.{l}.lstm.gates.conv", "flow_estimators.{l}.conv_lstm.0"),
    ("decoders.{l}.propagation.validity.conv", "flow_estimators.{l}.featprop_softsplat.conv1x1.0"),
    ("upconvs.{k}.conv", "upconv_layers.{k}.conv1.0"),
)

_RANGES = {"i": range(NUM_ENCODER_LEVELS), "j": range(2), "j3": range(3), "l": range(NUM_DECODER_LEVELS),
           "k": range(NUM_DECODER_LEVELS - 1)}


def _expand(ours: str, released: str) -> list[tuple[str, str]]:
    pairs = [(ours, released)]
    for name, values in _RANGES.items():
        token = "{" + name + "}"
        if token in ours:
            pairs = [(o.replace(token, str(v)), r.replace(token, str(v))) for o, r in pairs for v in values]
    return pairs


def released_to_ours() -> dict[str, str]:
    """Every released parameter name (without prefixes) -> our ``official`` preset's name."""
    mapping = {}
    for ours, released in KEY_TABLE:
        for o, r in _expand(ours, released):
            for leaf in ("weight", "bias"):
                mapping[f"{r}.{leaf}"] = f"{o}.{leaf}"
    return mapping


def strip_prefixes(key: str) -> str:
    """Remove the released wrapper prefix ``_model.`` and an optional DataParallel ``module.``."""
    for prefix in ("_model.", "module."):
        if key.startswith(prefix):
            key = key[len(prefix):]
    return key


def convert_state_dict(
    released: dict[str, Any], reference: dict[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """Map a released state dict onto ``reference`` (the official preset's state dict).

    Refuses (ValueError listing every problem) unknown keys, missing keys, duplicates after prefix
    stripping, non-tensors and shape mismatches.
    """
    mapping = released_to_ours()
    converted: dict[str, torch.Tensor] = {}
    seen: set[str] = set()
    problems: list[str] = []
    for key, value in released.items():
        ours = mapping.get(strip_prefixes(key))
        if ours is None:
            problems.append(f"unexpected key {key!r}")
            continue
        if ours in seen:
            problems.append(f"duplicate key {key!r} (maps to {ours!r} twice)")
            continue
        seen.add(ours)
        if not isinstance(value, torch.Tensor):
            problems.append(f"{key!r} is a {type(value).__name__}, not a tensor")
        elif tuple(value.shape) != tuple(reference[ours].shape):
            problems.append(f"shape mismatch for {key!r}: {tuple(value.shape)} in the file, "
                            f"{tuple(reference[ours].shape)} expected")
        else:
            converted[ours] = value.detach().to(reference[ours].dtype)
    inverse = {o: r for r, o in mapping.items()}
    problems += [f"missing key '_model.{inverse[ours]}'" for ours in reference if ours not in seen]
    if problems:
        head = "; ".join(problems[:20]) + (f"; ... ({len(problems) - 20} more)" if len(problems) > 20 else "")
        raise ValueError(f"state dict does not match the released Multi-Mono-SF model: {head}")
    return converted
