"""Self-describing, integrity-checked model checkpoints.

A checkpoint is a plain ``torch.save`` dict::

    {"format": "mmsf-checkpoint", "version": 1, "spec": model.spec, "state_dict": {...},
     **extra, "sha256": <hex digest of everything else>}

The digest is computed over a canonical walk of the content (keys, types, tensor dtypes, shapes and raw
bytes), so a flipped byte anywhere in the tensor data is caught on reading even where torch's zip reader
does not check CRCs; a truncated file fails in ``torch.load``. Reading uses ``weights_only=True``;
``extra`` may therefore only hold tensors, dicts, lists, tuples, numbers, strings, bools and None
(``collections.Counter``, used by MultiStepLR's state, is allowed too).
"""

from __future__ import annotations

import collections
import errno
import hashlib
import io
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mmsf.models.builder import build_model
from mmsf.utils.io import atomic_write_bytes

FORMAT = "mmsf-checkpoint"
VERSION = 1
_RESERVED = ("format", "version", "spec", "state_dict", "sha256")
_SAFE_GLOBALS = [collections.Counter]


def _check_plain(obj: Any, where: str) -> None:
    """Raise TypeError naming ``where`` if ``obj`` holds something weights_only loading would refuse."""
    # Exact types: numpy scalars subclass float but weights_only loading refuses them.
    if isinstance(obj, torch.Tensor) or obj is None or type(obj) in (bool, int, float, str, bytes):
        return
    if isinstance(obj, dict) and type(obj) in (dict, collections.OrderedDict, collections.Counter):
        for key, value in obj.items():
            if type(key) not in (str, int, float, bool):
                raise TypeError(f"{where}: dict key {key!r} of type {type(key).__name__} is not allowed")
            _check_plain(value, f"{where}[{key!r}]")
        return
    if type(obj) in (list, tuple):
        for i, value in enumerate(obj):
            _check_plain(value, f"{where}[{i}]")
        return
    name = f"{type(obj).__module__}.{type(obj).__qualname__}"
    raise TypeError(f"{where}: {name} cannot be stored in a checkpoint "
                    "(allowed: tensors, dicts, lists, tuples, numbers, strings, bools, None)")


def _digest(obj: Any, h) -> None:
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):
        h.update(f"D{type(obj).__name__}{len(obj)}".encode())
        for key in sorted(obj, key=lambda k: (type(k).__name__, repr(k))):
            _digest(key, h)
            _digest(obj[key], h)
    elif isinstance(obj, list | tuple):
        h.update(f"L{type(obj).__name__}{len(obj)}".encode())
        for value in obj:
            _digest(value, h)
    elif isinstance(obj, float):
        h.update(b"F" + struct.pack("<d", obj))
    elif isinstance(obj, bytes):
        h.update(b"B%d:" % len(obj) + obj)
    else:  # None, bool, int, str
        h.update(f"{type(obj).__name__}:{obj!r};".encode())


def content_digest(content: dict) -> str:
    """sha256 hex digest of a checkpoint dict, ignoring its "sha256" entry."""
    h = hashlib.sha256()
    _digest({k: v for k, v in content.items() if k != "sha256"}, h)
    return h.hexdigest()


def save_checkpoint(
    path: str | os.PathLike, *, model: nn.Module, extra: dict[str, Any] | None = None
) -> None:
    """Write ``model`` (its ``spec`` and weights) plus ``extra`` entries atomically to ``path``."""
    spec = getattr(model, "spec", None)
    if not isinstance(spec, dict) or "preset" not in spec:
        raise ValueError(f"{path}: the model has no .spec (build it with mmsf.models.build_model)")
    extra = dict(extra or {})
    clash = sorted(set(extra) & set(_RESERVED))
    if clash:
        raise ValueError(f"{path}: extra keys {clash} are reserved")
    _check_plain(spec, "spec")
    _check_plain(extra, "extra")
    content = {"format": FORMAT, "version": VERSION, "spec": spec,
               "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, **extra}
    content["sha256"] = content_digest(content)
    # Serialised in memory, then written by plain file I/O: torch's zip writer reports a full disk as
    # "enforce fail ... unexpected pos", without the path or the cause.
    buffer = io.BytesIO()
    torch.save(content, buffer)
    try:
        atomic_write_bytes(path, buffer.getbuffer())
    except OSError as exc:
        reason = "no space left on device" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
        raise OSError(exc.errno, f"{path}: cannot write the checkpoint ({buffer.tell()} bytes): {reason}; "
                      "nothing was written under this name") from exc


def _to_device(obj: Any, device) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.to(device)
    if isinstance(obj, dict):
        return type(obj)((k, _to_device(v, device)) for k, v in obj.items())
    if type(obj) in (list, tuple):
        return type(obj)(_to_device(v, device) for v in obj)
    return obj


def _verified_content(path: Path, data: bytes, map_location: str | torch.device) -> dict[str, Any]:
    """The checkpoint dict held in ``data`` (the bytes of ``path``), checked as ``read_checkpoint`` says."""
    try:
        with torch.serialization.safe_globals(_SAFE_GLOBALS):
            content = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError/UnpicklingError/EOFError/... on damaged files
        raise ValueError(f"{path}: unreadable checkpoint (truncated or corrupt?): {exc}") from None
    if not isinstance(content, dict) or content.get("format") != FORMAT:
        raise ValueError(f"{path}: not an mmsf checkpoint (no format={FORMAT!r} entry)")
    if content.get("version") != VERSION:
        version = content.get("version")
        raise ValueError(f"{path}: unsupported checkpoint version {version!r} (expected {VERSION})")
    for key in ("spec", "state_dict", "sha256"):
        if key not in content:
            raise ValueError(f"{path}: checkpoint lacks {key!r}")
    if content_digest(content) != content["sha256"]:
        raise ValueError(f"{path}: checksum mismatch, the checkpoint is corrupt")
    if torch.device(map_location) != torch.device("cpu"):
        content = _to_device(content, map_location)
    return content


def _read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    return path.read_bytes()


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load and verify a checkpoint written by ``save_checkpoint``; tensors end up on ``map_location``.

    Raises FileNotFoundError for a missing file and ValueError naming the path for a truncated, corrupt,
    foreign or tampered one.
    """
    path = Path(path)
    return _verified_content(path, _read_bytes(path), map_location)


def stored_config(extra: dict[str, Any]) -> dict[str, Any] | None:
    """The resolved experiment config in a checkpoint's ``extra`` entries (None for a bare model file).
    A dict, not the typed config: baseline checkpoints (make-baseline) store only the sections they have,
    and metrics files copy it as it was written."""
    config = extra.get("config") if isinstance(extra, dict) else None
    return config if isinstance(config, dict) else None


@dataclass(frozen=True)
class CheckpointRecord:
    """One checkpoint file, read and verified once (``read_record``): what evaluation and inference take
    from it, passed along instead of the path (which would be read again) or the raw dict."""

    path: Path
    sha256: str  # of the file's bytes: the provenance that metrics, exports and predictions record
    spec: dict[str, Any]  # build_model(spec["preset"], **spec["overrides"])
    state_dict: dict[str, torch.Tensor]  # on the CPU
    # the entries save_checkpoint stored beside the weights (training record: kind, step, config, ...)
    extra: dict[str, Any]

    @property
    def config(self) -> dict[str, Any] | None:
        """The resolved experiment config stored with the weights (``stored_config``)."""
        return stored_config(self.extra)

    def build_model(self) -> nn.Module:
        """The model of ``spec`` with these weights loaded strictly, on the CPU."""
        spec = self.spec
        try:
            model = build_model(spec["preset"], **spec.get("overrides", {}))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{self.path}: cannot rebuild the model from spec {spec!r}: {exc}") from None
        try:
            model.load_state_dict(self.state_dict, strict=True)
        except RuntimeError as exc:
            raise ValueError(f"{self.path}: weights do not match the {spec['preset']!r} model: "
                             f"{exc}") from None
        return model


def read_record(path: str | os.PathLike) -> CheckpointRecord:
    """Read ``path`` once: verify it (as ``read_checkpoint``) and hash its bytes."""
    path = Path(path)
    data = _read_bytes(path)
    content = _verified_content(path, data, "cpu")
    extra = {k: v for k, v in content.items() if k not in _RESERVED}
    nested = extra.get("extra")  # a record saved as save_checkpoint(extra={"extra": {...}}) is read as one
    if isinstance(nested, dict):
        extra = nested
    return CheckpointRecord(path=path, sha256=hashlib.sha256(data).hexdigest(), spec=content["spec"],
                            state_dict=content["state_dict"], extra=extra)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> nn.Module:
    """Rebuild the model from the checkpoint's spec and load its weights strictly."""
    return read_record(path).build_model().to(map_location)
