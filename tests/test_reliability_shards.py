"""Shard integrity on read, and a loader that cannot hang: per-member CRC-32 recorded in index.json and
checked for exactly the members read (strict: fail, else skip + count); an epoch of unreadable samples
is an error, not an endless loop; strict errors name the file without a worker traceback; workers die
with their parent."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import tarfile
import time
import zlib
from pathlib import Path

import pytest
import torch
from train_fixtures import HEIGHT, WIDTH, write_kitti_shards, write_raw_shards

from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import LoaderError, make_loader
from mmsf.data.shards.index import INDEX_NAME, shard_urls

torch.set_num_threads(1)
PLAIN = LoaderConfig(height=HEIGHT, width=WIDTH, windows="first", shardshuffle=False)


def _member(tar_path: Path, suffix: str) -> tarfile.TarInfo:
    with tarfile.open(tar_path) as tar:
        return next(m for m in tar.getmembers() if m.name.endswith(suffix))


def _flip_a_digit(tar_path: Path, suffix: str = "calib.json") -> None:
    """Change one digit of the first ``suffix`` member in place (same length, headers intact)."""
    member = _member(tar_path, suffix)
    data = bytearray(tar_path.read_bytes())
    body = data[member.offset_data:member.offset_data + member.size]
    pos = next(i for i, c in enumerate(body) if chr(c) in "123456789")
    data[member.offset_data + pos] = ord("1") if body[pos] != ord("1") else ord("2")
    tar_path.write_bytes(bytes(data))


def test_index_records_a_crc_of_every_member(tmp_path):
    out = write_raw_shards(tmp_path / "s", num_clips=3, num_shards=2)
    index = json.loads((out / INDEX_NAME).read_text())
    for entry in index["shards"]:
        with tarfile.open(out / entry["name"]) as tar:
            members = {m.name: zlib.crc32(tar.extractfile(m).read()) for m in tar.getmembers()}
        assert entry["member_crc32"] == members


@pytest.mark.parametrize("num_workers", [0, 1])
def test_a_flipped_digit_in_calib_json_is_caught(tmp_path, num_workers):
    out = write_raw_shards(tmp_path / "s", num_clips=3, num_shards=1)
    tar = Path(shard_urls(out)[0])
    key = _member(tar, "calib.json").name[: -len(".calib.json")]
    _flip_a_digit(tar)
    cfg = dataclasses.replace(PLAIN, num_workers=num_workers)
    loader = make_loader(shard_urls(out), cfg)
    keys = [k for batch in loader for k in batch.keys]
    assert key not in keys and len(keys) == 2
    assert loader.stats["skipped_keys"] == [key]
    assert "calib.json: bytes differ from those recorded in index.json (CRC-32 mismatch" in \
        loader.stats["errors"][0]["reason"]
    match = rf"shard-000000\.tar: sample {key}: {key}\.calib\.json: bytes differ"
    with pytest.raises(LoaderError, match=match) as err:
        list(make_loader(shard_urls(out), dataclasses.replace(cfg, strict=True)))
    assert "Traceback" not in str(err.value) and "DataLoader worker" not in str(err.value)


def test_a_flipped_image_byte_is_caught_where_it_is_read(tmp_path):
    out = write_raw_shards(tmp_path / "s", num_clips=2, num_shards=1)
    tar = Path(shard_urls(out)[0])
    member = _member(tar, "l3.png")
    data = bytearray(tar.read_bytes())
    data[member.offset_data + member.size - 20] ^= 0x01  # inside the last chunk's data or CRC
    tar.write_bytes(bytes(data))
    loader = make_loader(shard_urls(out), PLAIN)
    list(loader)
    assert loader.stats["skipped"] == 1 and "l3.png: bytes differ" in loader.stats["errors"][0]["reason"]


def test_a_tar_whose_size_differs_from_the_index_is_unreadable(tmp_path):
    out = write_raw_shards(tmp_path / "s", num_clips=2, num_shards=1)
    tar = Path(shard_urls(out)[0])
    with open(tar, "ab") as fh:
        fh.write(b"\0" * 512)
    with pytest.raises(LoaderError, match=r"shard-000000\.tar: unreadable shard \(.*shard-000000\.tar: "
                                          r"\d+ bytes, index\.json records \d+"):
        list(make_loader(shard_urls(out), dataclasses.replace(PLAIN, strict=True)))


def test_evaluate_refuses_a_changed_shard(tmp_path):
    """The issue's reproduction: a digit flipped in a KITTI 2015 tar's calib.json made evaluate report
    different numbers with exit 0."""
    from mmsf.commands import evaluate
    from mmsf.models import build_model
    from mmsf.models.checkpoint import save_checkpoint

    data = write_kitti_shards(tmp_path / "kitti", ids=[0, 1], num_shards=1)
    _flip_a_digit(Path(shard_urls(data)[0]))
    ckpt = tmp_path / "m.ckpt"
    model = build_model("mmsf", encoder_channels=(8, 8, 8, 8, 8), trunk_channels=(8, 8, 8),
                        head_channels=(8, 8), max_displacement=1)
    save_checkpoint(ckpt, model=model,
                    extra={"config": {"val_data": {"height": HEIGHT, "width": WIDTH}}})
    import argparse

    parser = argparse.ArgumentParser()
    evaluate.add_arguments(parser)
    args = parser.parse_args(["--checkpoint", str(ckpt), "--data", str(data), "--device", "cpu", "--quiet",
                              "--out", str(tmp_path / "m.json"), "--runtime-repeats", "0"])
    with pytest.raises(ValueError, match=r"calib\.json: bytes differ from those recorded in index\.json"):
        evaluate.run(args)
    assert not (tmp_path / "m.json").exists()


def _truncate_all(out: Path) -> None:
    for url in shard_urls(out):
        data = Path(url).read_bytes()
        Path(url).write_bytes(data[: len(data) // 3])


@pytest.mark.parametrize("num_workers", [0, 1])
def test_resampled_loader_over_unreadable_tars_fails_instead_of_spinning(tmp_path, num_workers):
    """All tars truncated, strict false, resampled: the epoch never ended (0 % forever)."""
    out = write_raw_shards(tmp_path / "s", num_clips=4, num_shards=2)
    _truncate_all(out)
    cfg = dataclasses.replace(PLAIN, resampled=True, epoch_samples=50, num_workers=num_workers, augment=True,
                              windows="random")
    with pytest.raises(LoaderError, match=r"loader epoch 0 \(rank 0\): (\d+) of \1 samples read were corrupt "
                                          r"or unreadable .*none was readable.*shard-00000\d\.tar"):
        list(make_loader(shard_urls(out), cfg))


def test_the_share_of_bad_samples_is_configurable(tmp_path):
    out = write_raw_shards(tmp_path / "s", num_clips=4, num_shards=1)
    tar = Path(shard_urls(out)[0])
    _flip_a_digit(tar, "meta.json")  # 1 of 4 samples bad
    loader = make_loader(shard_urls(out), PLAIN)
    assert sum(len(b.keys) for b in loader) == 3 and loader.stats["skipped"] == 1
    with pytest.raises(LoaderError, match=r"1 of 4 samples read were corrupt or unreadable \(more than "
                                          r"max_bad_fraction 0\.2\)"):
        list(make_loader(shard_urls(out), dataclasses.replace(PLAIN, max_bad_fraction=0.2)))
    lenient = make_loader(shard_urls(out), dataclasses.replace(PLAIN, max_bad_fraction=0.25))
    assert sum(len(b.keys) for b in lenient) == 3


def test_a_loader_worker_dies_with_its_parent(tmp_path):
    """A trainer killed while its worker is busy used to leave the worker spinning (orphaned)."""
    script = (
        "import os, sys, time\n"
        "from mmsf.data.loading.loader import die_with_parent\n"
        "parent = os.getpid()\n"
        "if os.fork() == 0:\n"
        "    die_with_parent(parent)\n"
        "    while True: pass  # busy, as a worker inside one item\n"
        "print(parent, flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    parent_pid = int(parent.stdout.readline())
    children = []
    for _ in range(100):
        children = _children(parent_pid)
        if children:
            break
        time.sleep(0.05)
    assert len(children) == 1
    os.kill(parent_pid, signal.SIGTERM)
    parent.wait(timeout=30)
    for _ in range(200):  # the kernel's SIGKILL arrives at once; wait for the zombie to be reaped by init
        if not _alive(children[0]):
            break
        time.sleep(0.05)
    assert not _alive(children[0])


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"
