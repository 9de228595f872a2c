"""``mmsf import-official CKPT --out OUT``: convert a released Multi-Mono-SF checkpoint.

The released files (visinf/multi-mono-sf: checkpoints/checkpoint_kitti_{selfsup,ft}.ckpt) are torch.save
dicts with "state_dict" (keys "_model.<module>..."), "epoch", "optimizer", "scheduler" and loss values.
Only the weights are kept; the output is an mmsf checkpoint of the ``official`` preset.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, metavar="CKPT", help="released checkpoint (.ckpt)")
    parser.add_argument("--out", type=Path, required=True, help="output mmsf checkpoint (.pt)")


def _load_released(path: Path) -> dict:
    import collections
    import pickle

    import torch

    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        # MultiStepLR's state holds a Counter; allowing it keeps weights_only loading for the rest.
        with torch.serialization.safe_globals([collections.Counter]):
            content = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise ValueError(f"{path}: torch.load(weights_only=True) refused the file; it holds objects other "
                         f"than weights and is not unpickled (that could run code): {exc}") from None
    except Exception as exc:
        raise ValueError(f"{path}: unreadable checkpoint (truncated or not a torch file?): {exc}") from None
    if isinstance(content, dict) and isinstance(content.get("state_dict"), dict):
        return content
    if isinstance(content, dict) and content and all(isinstance(v, torch.Tensor) for v in content.values()):
        return {"state_dict": content}  # a bare state dict
    raise ValueError(f"{path}: expected a dict with a 'state_dict' entry, got {type(content).__name__}")


def _check_finite(state: dict, path: Path) -> None:
    """Refuse weights with NaN or infinite entries (a damaged or diverged checkpoint): every prediction of
    the imported model would be NaN."""
    from mmsf.models.official import released_to_ours

    released = {ours: name for name, ours in released_to_ours().items()}
    for key, tensor in state.items():
        if tensor.is_floating_point():
            bad = int((~tensor.isfinite()).sum())
            if bad:
                raise ValueError(f"{path}: weight tensor {released.get(key, key)} (mmsf: {key}) holds {bad} "
                                 f"of {tensor.numel()} non-finite values (NaN or inf); not imported")


def run(args: argparse.Namespace) -> int:
    from mmsf.models.builder import build_model
    from mmsf.models.checkpoint import save_checkpoint
    from mmsf.models.official import convert_state_dict

    content = _load_released(args.checkpoint)
    model = build_model("official")
    try:
        state = convert_state_dict(content["state_dict"], model.state_dict())
    except ValueError as exc:
        raise ValueError(f"{args.checkpoint}: {exc}") from None
    _check_finite(state, args.checkpoint)
    model.load_state_dict(state, strict=True)
    extra = {"imported_from": str(args.checkpoint)}
    if type(content.get("epoch")) is int:
        extra["source_epoch"] = content["epoch"]
    save_checkpoint(args.out, model=model, extra=extra)
    print(f"wrote {args.out} ({len(state)} tensors, preset 'official')")
    return 0
