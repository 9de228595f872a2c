"""Rough edges of the run commands: a full disk while a checkpoint is written, a nonsensical --max-samples."""

from __future__ import annotations

import errno
import subprocess
import sys
from pathlib import Path

import pytest
from train_fixtures import TINY_MODEL

from mmsf.models import build_model, read_checkpoint, save_checkpoint

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def tiny_disk(tmp_path):
    """A 64 KiB tmpfs: a real full disk (needs the right to mount, e.g. root; skipped otherwise)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)],
                            capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {result.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "--lazy", str(mount)], check=True)  # lazy: a file still open there


def test_a_full_disk_while_writing_a_checkpoint_names_the_path_and_the_cause(tiny_disk):
    model = build_model("mmsf", **TINY_MODEL)  # ~150 KB of weights: more than the disk holds
    small = tiny_disk / "small.ckpt"
    save_checkpoint(small, model=build_model("constant", disparity=0.1))  # what fits is written as before
    path = tiny_disk / "run" / "final.ckpt"
    with pytest.raises(OSError, match=rf"{path}: cannot write the checkpoint \(\d+ bytes\): no space left on "
                                      "device") as caught:
        save_checkpoint(path, model=model)
    assert caught.value.errno == errno.ENOSPC
    assert sorted(p.name for p in path.parent.iterdir()) == []  # no temporary, nothing half-written
    assert read_checkpoint(small)["spec"]["preset"] == "constant"


def test_max_samples_must_be_positive(tmp_path):
    for value in ("-1", "0"):
        result = subprocess.run([sys.executable, "-m", "mmsf", "evaluate", "--checkpoint", "x.ckpt", "--data",
                                 str(tmp_path), "--out", str(tmp_path / "m.json"), "--max-samples", value],
                                capture_output=True, text=True, env={"PYTHONPATH": str(REPO), "PATH": ""})
        assert result.returncode == 2
        assert f"argument --max-samples: must be a positive integer, got {value}" in result.stderr
