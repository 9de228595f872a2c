from dataclasses import dataclass, field
from typing import Literal

import pytest

from mmsf.config import ConfigError, from_dict, load_config, save_config


@dataclass(frozen=True)
class Inner:
    lr: float
    milestones: tuple[int, ...] = (1, 2)


@dataclass(frozen=True)
class Outer:
    name: str
    inner: Inner
    mode: Literal["a", "b"] = "a"
    size: tuple[int, int] | None = None
    tags: dict[str, int] = field(default_factory=dict)


def test_roundtrip(tmp_path):
    cfg = from_dict(Outer, {"name": "x", "inner": {"lr": 1}, "size": [3, 4]})
    assert cfg.inner.lr == 1.0 and isinstance(cfg.inner.lr, float) and cfg.size == (3, 4)
    save_config(cfg, tmp_path / "c.yaml")
    assert load_config(tmp_path / "c.yaml", Outer) == cfg


def test_unknown_key_names_key_and_file(tmp_path):
    p = tmp_path / "exp.yaml"
    p.write_text("name: x\ninner: {lr: 1.0, lrr: 2}\n")
    with pytest.raises(ConfigError, match=r"exp.yaml: inner: unknown key\(s\) \['lrr'\]"):
        load_config(p, Outer)


def test_missing_and_wrong_type(tmp_path):
    p = tmp_path / "exp.yaml"
    p.write_text("inner: {lr: 1.0}\n")
    with pytest.raises(ConfigError, match="exp.yaml: name: missing required key"):
        load_config(p, Outer)
    p.write_text("name: x\ninner: {lr: fast}\n")
    with pytest.raises(ConfigError, match="inner.lr: expected a number"):
        load_config(p, Outer)
    p.write_text("name: x\ninner: {lr: 1}\nmode: c\n")
    with pytest.raises(ConfigError, match="mode: expected one of"):
        load_config(p, Outer)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml", Outer)


def test_atomic_writes_get_normal_permissions(tmp_path):
    import os
    import stat

    from mmsf.utils.io import atomic_write_text

    mask = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "x.txt", "hi")
    finally:
        os.umask(mask)
    mode = stat.S_IMODE((tmp_path / "x.txt").stat().st_mode)
    assert mode == 0o644, f"artifact should be rw-r--r-- under umask 022, got {oct(mode)}"
    assert not list(tmp_path.glob(".x.txt.*")), "temporary file left behind"
