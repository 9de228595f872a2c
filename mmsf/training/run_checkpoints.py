"""Training checkpoints: ``latest`` (full state, for resuming), ``best`` and ``final`` (weights + record).

Layout inside a run directory::

    DIR/checkpoints/latest.ckpt        every ckpt_interval steps: model, optimizer, scheduler, step,
    DIR/checkpoints/latest.prev.ckpt   data-stream positions, RNG states, resolved config, code version
    DIR/checkpoints/best.ckpt          model + step + validation value (best = min)
    DIR/final.ckpt                     model + record, written last: the file that proves the stage finished

All files are written by ``mmsf.models.checkpoint.save_checkpoint`` (atomic) and read back with
``read_checkpoint`` (truncated/corrupt files raise ValueError and are never loaded). Before a new
``latest`` is written the old one is renamed to ``latest.prev``; on resume a corrupt ``latest`` is
reported and ``latest.prev`` used; if every checkpoint present is unreadable the run fails.
"""

from __future__ import annotations

import logging
import random
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

import mmsf
from mmsf.models.checkpoint import read_checkpoint, save_checkpoint

log = logging.getLogger(__name__)

LATEST = "latest.ckpt"
LATEST_PREV = "latest.prev.ckpt"
BEST = "best.ckpt"
FINAL = "final.ckpt"


@dataclass
class TrainingState:
    """What the loop needs besides model/optimizer/scheduler to continue exactly where it stopped."""

    step: int = 0  # number of optimizer updates done
    best_value: float | None = None  # lowest validation value so far
    best_step: int | None = None
    # per rank: stream name -> DataStream.state_dict()
    data: list[dict[str, dict[str, int]]] = field(default_factory=list)


def code_version() -> str:
    """``mmsf.__version__``, plus ``git describe --always --dirty`` of the source tree when available."""
    root = Path(mmsf.__file__).resolve().parent.parent
    try:
        described = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--tags"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        described = ""
    return f"{mmsf.__version__}+git.{described}" if described else mmsf.__version__


def capture_rng(device: torch.device) -> dict[str, Any]:
    """RNG states as plain lists/tensors (``torch.load(weights_only=True)`` cannot read numpy arrays)."""
    py_version, py_state, py_gauss = random.getstate()
    np_state = np.random.get_state(legacy=False)
    states: dict[str, Any] = {
        "python": [py_version, list(py_state), py_gauss],
        "numpy": {
            "key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "torch": torch.get_rng_state(),
    }
    if device.type == "cuda":
        states["cuda"] = torch.cuda.get_rng_state(device)
    return states


def restore_rng(states: dict[str, Any], device: torch.device) -> None:
    version, py_state, gauss = states["python"]
    random.setstate((version, tuple(py_state), gauss))
    np_state = states["numpy"]
    np.random.set_state(
        {
            "bit_generator": "MT19937",
            "state": {"key": np_state["key"].numpy().astype(np.uint32), "pos": np_state["pos"]},
            "has_gauss": np_state["has_gauss"],
            "gauss": np_state["gauss"],
        }
    )
    torch.set_rng_state(states["torch"])
    if device.type == "cuda" and "cuda" in states:
        torch.cuda.set_rng_state(states["cuda"], device)


def _record(*, kind: str, step: int, config: dict, extra: dict | None = None) -> dict[str, Any]:
    return {"kind": kind, "step": step, "config": config, "code_version": code_version(), **(extra or {})}


def save_latest(
    ckpt_dir: Path,
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    state: TrainingState,
    config: dict,
    device: torch.device,
) -> Path:
    """Write ``latest.ckpt`` (the previous one survives as ``latest.prev.ckpt``)."""
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    latest = ckpt_dir / LATEST
    extra = _record(
        kind="training",
        step=state.step,
        config=config,
        extra={
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "best_value": state.best_value,
            "best_step": state.best_step,
            "data": state.data,
            "rng": capture_rng(device),
        },
    )
    if latest.exists():
        # A crash between this rename and the atomic write below leaves only latest.prev: resume uses it.
        latest.replace(ckpt_dir / LATEST_PREV)
    save_checkpoint(latest, model=model, extra=extra)
    return latest


def save_weights(
    path: Path, *, model: torch.nn.Module, kind: str, step: int, config: dict, extra: dict | None = None
) -> Path:
    """Write a weights-only checkpoint (``best`` or ``final``) that load_checkpoint can rebuild."""
    save_checkpoint(path, model=model, extra=_record(kind=kind, step=step, config=config, extra=extra))
    return path


def checkpoint_extra(payload: dict, path: Path) -> dict[str, Any]:
    """The training record that save_checkpoint stored beside the weights (its ``extra`` entries)."""
    if "step" not in payload or "kind" not in payload:
        raise ValueError(f"{path}: not an mmsf training checkpoint (no kind/step record)")
    return payload


def resume_candidates(ckpt_dir: Path) -> list[Path]:
    """The resume checkpoints present in ``ckpt_dir`` (``latest``, then ``latest.prev``), read or not."""
    return [p for p in (ckpt_dir / LATEST, ckpt_dir / LATEST_PREV) if p.exists()]


def find_resume_checkpoint(ckpt_dir: Path) -> tuple[Path, dict] | None:
    """The newest readable resume checkpoint as (path, payload), or None if the directory holds none.

    A corrupt or truncated ``latest`` is reported and ``latest.prev`` tried; if checkpoint files exist
    but none can be read this raises RuntimeError: a run never silently restarts from scratch.
    """
    present = resume_candidates(ckpt_dir)
    if not present:
        return None
    problems = []
    for path in present:
        try:
            payload = read_checkpoint(path, map_location="cpu")
            extra = checkpoint_extra(payload, path)
            if extra.get("kind") != "training" or "optimizer" not in extra:
                raise ValueError(f"{path}: not a resumable training checkpoint (kind={extra.get('kind')!r})")
        except ValueError as exc:
            log.error("cannot resume from %s: %s", path, exc)
            problems.append(str(exc))
            continue
        if problems:
            log.warning("resuming from the previous checkpoint %s (step %d)", path, extra["step"])
        return path, payload
    raise RuntimeError(
        f"{ckpt_dir}: no readable checkpoint to resume from ({'; '.join(problems)}); "
        "refusing to restart from scratch: delete the directory to start over"
    )


def config_differences(saved: dict, current: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two resolved config dicts."""
    keys = sorted(set(saved) | set(current))
    diffs = []
    for key in keys:
        a, b = saved.get(key, "<missing>"), current.get(key, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += config_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            diffs.append(f"{prefix}{key}: {a!r} -> {b!r}")
    return diffs


def checkpoint_config_differences(payload: dict, path: Path, *, config: dict) -> list[str]:
    """``config_differences`` between the config a checkpoint was written under and ``config``."""
    return config_differences(_listify(checkpoint_extra(payload, path)["config"]), _listify(config))


def restore_training(
    payload: dict,
    path: Path,
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    config: dict,
    device: torch.device,
) -> TrainingState:
    """Load a ``latest`` payload into model/optimizer/scheduler/RNG; refuse a different config."""
    extra = checkpoint_extra(payload, path)
    diffs = checkpoint_config_differences(payload, path, config=config)
    if diffs:
        raise ValueError(f"{path}: the experiment config differs from the checkpoint's: {'; '.join(diffs)}")
    model.load_state_dict(payload["state_dict"])
    optimizer.load_state_dict(extra["optimizer"])
    scheduler.load_state_dict(extra["scheduler"])
    restore_rng(extra["rng"], device)
    return TrainingState(
        step=int(extra["step"]),
        best_value=extra["best_value"],
        best_step=extra["best_step"],
        data=[{name: dict(position) for name, position in rank.items()} for rank in extra["data"]],
    )


def _listify(obj: Any) -> Any:
    """Tuples and lists compare equal after a save/load round trip."""
    if isinstance(obj, dict):
        return {k: _listify(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_listify(v) for v in obj]
    return obj
