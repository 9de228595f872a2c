"""Frozen, typed configs loaded strictly from YAML.

Every config is a (nested) frozen dataclass. ``load_config(path, cls)`` builds it from a YAML file:
an unknown key, a missing key or a value of the wrong type is an error that names the key and the
file. ``save_config(cfg, path)`` writes the resolved config (every field, defaults included) so that
it can sit beside the artifact it produced and be loaded back with ``load_config``.

A file may start from another one: ``base: other.yaml`` (relative to the file's folder) takes every
value of ``other.yaml`` (itself resolved the same way) and the file's own values on top; mappings merge
key by key, anything else (lists included) is replaced whole, ``key: null`` sets null. ``read_config``
gives the merged mapping; ``load_config`` validates it, and an error names the file that gave the
offending key (a child's unknown key is reported against the child file).

Fields with a default may be omitted in YAML; fields without one are required. Supported field
types: bool, int, float, str, None-able (``X | None``), tuple[X, ...], tuple[X, Y], Literal[...],
dict[str, X] and nested dataclasses.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import os
import types
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import yaml

from mmsf.utils.io import atomic_write_text
from mmsf.utils.safe_yaml import read_yaml_file

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file does not match its schema. The message names the file and the key; ``key`` is the
    dotted key the error is about (None when it is about the whole file)."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            with contextlib.suppress(ConfigError):  # the next member may fit; none fitting is raised below
                return _coerce(value, arg, where)
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}", where)
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{where}: expected one of {list(get_args(tp))}, got {value!r}", where)
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {value!r}", where)
        return _build(tp, value, where)
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}", where)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected a list of {len(args)} items, got {len(value)}", where)
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict:
        key_tp, val_tp = get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}", where)
        return {_coerce(k, key_tp, where): _coerce(v, val_tp, f"{where}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}", where)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}", where)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}", where)
        if not math.isfinite(value):  # YAML's .inf / .nan: no setting of ours means them
            raise ConfigError(f"{where}: expected a finite number, got {value!r}", where)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}", where)
        return value
    raise ConfigError(f"{where}: unsupported config field type {_type_name(tp)}", where)


def _build(cls: type[T], data: dict, where: str) -> T:
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        at = f"{where}: " if where else ""  # top-level keys: from_dict prefixes the file name
        raise ConfigError(f"{at}unknown key(s) {unknown} for {cls.__name__}; allowed: {sorted(fields)}",
                          f"{where}.{unknown[0]}" if where else unknown[0])
    kwargs = {}
    for name, field in fields.items():
        key_where = f"{where}.{name}" if where else name
        if name in data:
            kwargs[name] = _coerce(data[name], hints[name], key_where)
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{key_where}: missing required key for {cls.__name__}", key_where)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}", where or None) from None


def from_dict(cls: type[T], data: dict, source: str = "<dict>") -> T:
    """Build ``cls`` strictly from a plain mapping; errors are prefixed with ``source``."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    try:
        return _build(cls, data, "")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}", exc.key) from None


def read_yaml(path: str | os.PathLike):
    """Parse a YAML file strictly and within bounds (``mmsf.utils.safe_yaml.read_yaml_file``: a regular
    file of at most 1 MiB, aliases expanded to at most 10^5 values, UTF-8 only, no duplicate keys);
    errors name the file (ConfigError)."""
    path = Path(path)
    try:
        return read_yaml_file(path)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except ValueError as exc:  # YamlFileError, or read_bounded's refusal of a FIFO / device / huge file
        raise ConfigError(str(exc)) from None


BASE_KEY = "base"


def _merge(into: dict, over: dict, origins: dict[str, Path], source: Path, prefix: str) -> None:
    """``over`` merged into ``into`` in place; ``origins`` records ``source`` for every key it states."""
    for key, value in over.items():
        dotted = f"{prefix}.{key}" if prefix else str(key)
        origins[dotted] = source
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value, origins, source, dotted)
        else:
            into[key] = copy.deepcopy(value)
            if isinstance(value, dict):
                origins.update(dict.fromkeys(_dotted_keys(value, dotted), source))


def _dotted_keys(data: dict, prefix: str):
    for key, value in data.items():
        dotted = f"{prefix}.{key}"
        yield dotted
        if isinstance(value, dict):
            yield from _dotted_keys(value, dotted)


def _resolve(path: Path, chain: tuple[Path, ...]) -> tuple[dict, dict[str, Path]]:
    """The mapping of ``path`` with its ``base:`` chain merged underneath, and each key's file."""
    here = path.resolve()
    if here in chain:
        cycle = " -> ".join(str(p) for p in (*chain[chain.index(here):], here))
        raise ConfigError(f"{chain[-1]}: {BASE_KEY}: the base chain loops ({cycle})", BASE_KEY)
    data = read_yaml(path)
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    merged: dict = {}
    origins: dict[str, Path] = {}
    if BASE_KEY in data:
        data = dict(data)
        base = data.pop(BASE_KEY)
        if not isinstance(base, str) or not base:
            raise ConfigError(f"{path}: {BASE_KEY}: expected a YAML file name (relative to {path.parent}), "
                              f"got {base!r}", BASE_KEY)
        base_path = path.parent / base
        if not base_path.is_file():
            raise ConfigError(f"{path}: {BASE_KEY}: {base_path} not found", BASE_KEY)
        merged, origins = _resolve(base_path, (*chain, here))
    _merge(merged, data, origins, path, "")
    return merged, origins


def merge_config(base: dict, changes: dict) -> dict:
    """``base`` with ``changes`` on top, as ``base:`` merges a file over its base (a new mapping)."""
    merged = copy.deepcopy(base)
    _merge(merged, changes, {}, Path(), "")
    return merged


def read_config(path: str | os.PathLike) -> dict:
    """The mapping a config file stands for: ``read_yaml`` with its ``base:`` chain resolved."""
    return _resolve(Path(path), ())[0]


def _origin(origins: dict[str, Path], key: str | None) -> Path | None:
    """The file that gave ``key`` or the nearest mapping above it (``a.b[2].c`` -> ``a.b`` -> ``a``)."""
    while key:
        if key in origins:
            return origins[key]
        cut = max(key.rfind("."), key.rfind("["))
        key = key[:cut] if cut > 0 else ""
    return None


def load_config(path: str | os.PathLike, cls: type[T]) -> T:
    """Load a frozen dataclass ``cls`` from the YAML file ``path`` (strict: see module docstring)."""
    path = Path(path)
    data, origins = _resolve(path, ())
    try:
        return _build(cls, data, "")
    except ConfigError as exc:
        source = _origin(origins, exc.key) or path
        via = "" if source == path else f" (a base of {path})"
        raise ConfigError(f"{source}{via}: {exc}", exc.key) from None


def to_dict(cfg: Any) -> Any:
    """Plain (YAML/JSON-safe) representation of a config dataclass; tuples become lists."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, tuple | list):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    return cfg


def dump_config(cfg: Any) -> str:
    """YAML text of the resolved config (every field, defaults included)."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def save_config(cfg: Any, path: str | os.PathLike) -> None:
    """Write the resolved config as YAML, atomically."""
    atomic_write_text(path, dump_config(cfg))


def replace(cfg: T, **changes: Any) -> T:
    """A copy of a frozen config with some fields changed (run-level overrides)."""
    return dataclasses.replace(cfg, **changes)


__all__ = [
    "ConfigError",
    "dump_config",
    "from_dict",
    "load_config",
    "merge_config",
    "read_config",
    "read_yaml",
    "replace",
    "save_config",
    "to_dict",
]
