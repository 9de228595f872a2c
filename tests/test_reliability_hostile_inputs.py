"""Hostile inputs of `mmsf curate-wsvd` and `mmsf train --config` fail fast, in bounded memory, naming
the file: a few hundred bytes of pickle or YAML whose shared references expand to 9^9 values, a clip
manifest nested 10^5 deep, /dev/zero or a FIFO as the config; and a --report path that would lose output
is refused before any work."""

from __future__ import annotations

import os
import resource
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mmsf.data.wsvd.curate import curate_wsvd
from mmsf.data.wsvd.filters import CurationConfig
from mmsf.utils.safe_yaml import read_yaml_file

REPO = Path(__file__).resolve().parents[1]
MEMORY_LIMIT = 3 << 29  # 1.5 GiB of address space: the command needs ~0.5; expanding a bomb needs far more


def _unicode(text: str) -> bytes:  # pickle BINUNICODE
    data = text.encode()
    return b"X" + struct.pack("<I", len(data)) + data


def nested_list_pickle(levels: int = 9, fanout: int = 9) -> bytes:
    """A protocol-2 WSVD clip pickle ``[{"name": "v", "clips": [{"frames": L}]}]`` where L nests
    ``levels`` lists of ``fanout`` references to the one list below (``fanout ** levels`` ints)."""
    out = bytearray(b"\x80\x02")  # PROTO 2
    out += b"]q\x00(" + b"K\x00" * fanout + b"e0"  # [0]*fanout, memo 0, popped
    for level in range(1, levels):
        out += b"]q" + bytes([level]) + b"(" + (b"h" + bytes([level - 1])) * fanout + b"e0"
    out += b"](}(" + _unicode("name") + _unicode("v") + _unicode("clips")
    out += b"](}(" + _unicode("frames") + b"h" + bytes([levels - 1]) + b"ueue."  # SETITEMS, APPENDS x2
    return bytes(out)


YAML_BOMB = "min_width: [" + ", ".join(
    ["&a [x, x, x, x, x, x, x, x, x]"]
    + [f"&{c} [{', '.join([f'*{p}'] * 9)}]" for p, c in zip("abcdefgh", "bcdefghi")]) + "]\n"


def _limit_memory():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def _curate(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    videos = tmp_path / "videos"
    videos.mkdir(exist_ok=True)
    (videos / "v.mp4").write_bytes(b"not a video")  # never opened: the inputs fail first
    start = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "mmsf", "curate-wsvd", "--videos", str(videos), "--out",
                             str(tmp_path / "shards"), "--report", str(tmp_path / "report.json"),
                             "--no-progress", *args], capture_output=True, text=True, timeout=120,
                            env={**os.environ, "PYTHONPATH": str(REPO)}, preexec_fn=_limit_memory)
    assert time.monotonic() - start < 60
    return result


def test_the_bomb_fixtures_are_what_they_claim():
    import pickle

    bomb = nested_list_pickle()
    assert len(bomb) < 300
    frames = pickle.loads(bomb)[0]["clips"][0]["frames"]  # shared references: cheap to load
    depth = 0
    while isinstance(frames, list):
        assert len(frames) == 9 and all(f is frames[0] for f in frames)
        frames, depth = frames[0], depth + 1
    assert depth == 9 and len(YAML_BOMB) < 1500


@pytest.mark.parametrize("name,content,option,message", [
    ("bomb.pkl", nested_list_pickle(), "--clips", "clip list holds more than 10000000 values"),
    ("deep.json", b"[" * 100_000 + b"]" * 100_000, "--clips", "clip manifest nests too deeply"),
    ("bomb.yaml", YAML_BOMB.encode(), "--config", "more than 100000 values once its aliases are expanded"),
    ("/dev/zero", None, "--config", "YAML file must be a regular file, this is a device"),
    ("config.yaml", "fifo", "--config", "YAML file must be a regular file, this is a FIFO"),
])
def test_hostile_inputs_are_refused_naming_the_file(tmp_path, name, content, option, message):
    path = Path(name) if content is None else tmp_path / name
    if content == "fifo":
        os.mkfifo(path)  # no writer: a plain open() blocks forever (the subprocess timeout catches it)
    elif content is not None:
        path.write_bytes(content)
    result = _curate(tmp_path, option, str(path))
    assert result.returncode != 0
    assert f"{path}: {message}" in result.stderr, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "shards").exists() and not (tmp_path / "report.json").exists()


def test_an_oversized_looped_or_duplicate_keyed_config_is_refused(tmp_path):
    big = tmp_path / "big.yaml"
    big.write_bytes(b"# " + b"x" * (1 << 20) + b"\n")
    with pytest.raises(ValueError, match=f"{big}: YAML file is larger than 1048576 bytes"):
        read_yaml_file(big)
    looped = tmp_path / "loop.yaml"
    looped.write_text("min_width: &a [1, *a]\n")
    with pytest.raises(ValueError, match=f"{looped}: recursive alias"):
        read_yaml_file(looped)
    dup = tmp_path / "dup.yaml"
    dup.write_text("min_width: 1\nmin_width: 2\n")
    with pytest.raises(ValueError, match=f"{dup}: invalid YAML .*duplicate key 'min_width'"):
        read_yaml_file(dup)
    ok = tmp_path / "ok.yaml"
    ok.write_text("min_width: 64\nshared: &s [1, 2]\nagain: *s\n")
    assert read_yaml_file(ok) == {"min_width": 64, "shared": [1, 2], "again": [1, 2]}


@pytest.mark.parametrize("report,problem", [
    ("report.png", "--report must be a .json file"),
    ("shards/report.json", "--report lies inside --out"),
    ("shards", "--report must be a .json file"),
])
def test_a_report_path_that_would_lose_output_is_refused_before_any_work(tmp_path, report, problem):
    videos = tmp_path / "videos"
    videos.mkdir()
    (videos / "v.mp4").write_bytes(b"not a video")  # would be analysed (and dropped) if work started
    (tmp_path / "report.png").write_bytes(b"a picture the user keeps")
    with pytest.raises(ValueError, match=f"{tmp_path / report}: {problem}"):
        curate_wsvd(out_dir=tmp_path / "shards", report_path=tmp_path / report, cfg=CurationConfig(),
                    videos=videos, progress=False)
    assert (tmp_path / "report.png").read_bytes() == b"a picture the user keeps"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.png", "videos"]


EXPERIMENT_BOMB = YAML_BOMB.replace("min_width:", "optim:\n  betas:")


@pytest.mark.parametrize("name,content,message", [
    ("bomb.yaml", EXPERIMENT_BOMB.encode(), "more than 100000 values once its aliases are expanded"),
    ("/dev/zero", None, "YAML file must be a regular file, this is a device"),
])
def test_train_refuses_a_hostile_config_naming_it(tmp_path, name, content, message):
    # every YAML the package reads goes through the bounded reader, the experiment config included
    path = Path(name) if content is None else tmp_path / name
    if content is not None:
        path.write_bytes(content)
    start = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "mmsf", "train", "--config", str(path), "--train-shards",
                             str(tmp_path / "none"), "--out", str(tmp_path / "run"), "--threads", "1"],
                            capture_output=True, text=True, timeout=120,
                            env={**os.environ, "PYTHONPATH": str(REPO)}, preexec_fn=_limit_memory)
    assert time.monotonic() - start < 60
    assert result.returncode == 2, result.stderr[-2000:]
    assert f"mmsf train: error: {path}: {message}" in result.stderr, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
