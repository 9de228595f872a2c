"""The loader on real shards: windows, determinism, corrupt samples, ranks and workers."""

from __future__ import annotations

import dataclasses
import logging

import pytest
import torch
import webdataset as wds
from test_shard_fixtures import make_train_shards, one_torch_thread

from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import make_loader
from mmsf.data.shards.index import shard_urls
from mmsf.data.shards.tar_writer import write_tar

A, B, C = (f"2011_09_26_drive_000{i}_sync" for i in (1, 2, 3))
FRAMES = {A: 13, B: 9}
PLAIN = LoaderConfig(height=32, width=96, augment=False, windows="all")


single_thread = pytest.fixture(autouse=True)(one_torch_thread)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return make_train_shards(tmp_path_factory.mktemp("loader"), train=FRAMES, val={C: 5}, num_shards=4)


def identity(batch, i=0, t=0) -> tuple[int, int, int]:
    """(frame, camera, drive number) from the identity pixel of an un-augmented frame."""
    return tuple(int(round(float(x) * 255)) for x in batch.left[i, t, :, 0, 0])


def all_windows():
    return {(d, s) for d, n in FRAMES.items() for s in range(n - 4)}


def test_every_window_is_delivered_with_the_right_frames(shards):
    seen = set()
    for batch in make_loader(shard_urls(shards), PLAIN):
        drive = batch.keys[0].rsplit("-", 1)[0]
        frames = batch.frames[0]
        assert frames == tuple(range(frames[0], frames[0] + 5))
        for t, frame in enumerate(frames):
            assert identity(batch, t=t) == (frame, 2, int(drive[17:21]))
            assert int(round(float(batch.right[0, t, 1, 0, 0]) * 255)) == 3
        assert (drive, frames[0]) not in seen
        seen.add((drive, frames[0]))
    assert seen == all_windows()


def test_random_windows_one_per_sample_and_all_reached_over_epochs(shards):
    cfg = dataclasses.replace(PLAIN, windows="random")
    loader = make_loader(shard_urls(shards), cfg)
    seen = set()
    for _ in range(30):
        epoch = [(b.keys[0], b.frames[0][0]) for b in loader]
        assert len(epoch) == 5 and len({k for k, _ in epoch}) == 5  # one window per stored sample
        seen |= {(k.rsplit("-", 1)[0], f) for k, f in epoch}
    assert seen == all_windows()
    first_windows = make_loader(shard_urls(shards), dataclasses.replace(PLAIN, windows="first"))
    first = [b.frames[0][0] for b in first_windows]
    assert sorted(first) == [0, 0, 4, 4, 8]


def test_same_seed_same_batches_and_workers_cover_everything(shards):
    cfg = LoaderConfig(height=24, width=64, crop_hw=(30, 90), augment=True, shuffle_buffer=4, seed=7)

    def run(c):
        return [(b.keys, b.left.clone(), b.k_left.clone()) for b in make_loader(shard_urls(shards), c)]

    one, two = run(cfg), run(cfg)
    assert [k for k, _, _ in one] == [k for k, _, _ in two]
    assert all(torch.equal(a, b) and torch.equal(ka, kb) for (_, a, ka), (_, b, kb) in zip(one, two))
    other = run(dataclasses.replace(cfg, seed=8))
    assert any(not torch.equal(a, b) for (_, a, _), (_, b, _) in zip(one, other))
    loader = make_loader(shard_urls(shards), dataclasses.replace(PLAIN, num_workers=2, batch_size=2))
    batches = list(loader)
    assert sum(len(b.keys) for b in batches) == len(all_windows()) == loader.stats["clips"]


def test_two_ranks_see_disjoint_shards(shards, monkeypatch):
    urls = shard_urls(shards)
    keys = []
    for rank in (0, 1):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        keys.append({b.keys[0] for b in make_loader(urls, dataclasses.replace(PLAIN, windows="first"))})
    assert keys[0] and keys[1] and not keys[0] & keys[1] and len(keys[0] | keys[1]) == 5
    explicit = {b.keys[0] for b in make_loader(urls, dataclasses.replace(PLAIN, windows="first", rank=1,
                                                                          world_size=2))}
    assert explicit == keys[1]
    with pytest.raises(ValueError, match="5 ranks"):
        make_loader(urls, dataclasses.replace(PLAIN, rank=0, world_size=5))


def test_resampled_epoch_has_the_requested_length(shards):
    cfg = LoaderConfig(height=32, width=96, augment=True, resampled=True, epoch_samples=7, batch_size=2)
    loader = make_loader(shard_urls(shards), cfg)
    assert [len(b.keys) for b in loader] == [2, 2, 2, 2] and loader.stats["clips"] == 8


@pytest.fixture()
def corrupt_shard(shards, tmp_path):
    good = list(wds.WebDataset(shard_urls(shards), shardshuffle=False))[:4]

    def clean(s):
        return {k: v for k, v in s.items() if k == "__key__" or not k.startswith("__")}

    samples = [clean(s) for s in good]
    samples[1]["l2.png"] = samples[1]["l2.png"][:200]  # truncated image
    del samples[2]["r1.png"]  # missing field
    samples[3]["meta.json"] = b"{not json"
    path = tmp_path / "bad.tar"
    write_tar(path, samples)
    return str(path), [s["__key__"] for s in samples]


def test_corrupt_samples_are_skipped_counted_and_reported(corrupt_shard, caplog):
    url, keys = corrupt_shard
    loader = make_loader([url], dataclasses.replace(PLAIN, windows="first"))
    with caplog.at_level(logging.WARNING, logger="mmsf.data.loading.loader"):
        batches = list(loader)
    assert [b.keys[0] for b in batches] == [keys[0]]
    assert loader.stats["skipped"] == 3 and loader.stats["skipped_keys"] == keys[1:]
    reasons = [e["reason"] for e in loader.stats["errors"]]
    assert "l2.png" in reasons[0] and "r1.png" in reasons[1] and "meta.json" in reasons[2]
    assert "3 corrupt samples skipped" in caplog.text and keys[1] in caplog.text


def test_strict_mode_names_shard_and_key(corrupt_shard):
    url, keys = corrupt_shard
    with pytest.raises(ValueError, match=rf"bad.tar: sample {keys[1]}: .*l2.png"):
        list(make_loader([url], dataclasses.replace(PLAIN, strict=True)))


def test_truncated_tar_is_reported(shards, tmp_path):
    import tarfile
    from pathlib import Path

    data = Path(shard_urls(shards)[0]).read_bytes()
    path = tmp_path / "cut.tar"
    path.write_bytes(data[: len(data) // 2 + 100])
    # the samples before the cut are read whole; the cut one ends the shard, counted once as skipped
    with tarfile.open(shard_urls(shards)[0]) as tar:
        members = tar.getmembers()
    cut = len(data) // 2 + 100
    key_of = [m.name.split(".", 1)[0] for m in members]
    straddling = next(k for k, m in zip(key_of, members) if m.offset_data + m.size > cut)
    complete = sorted(set(key_of[: key_of.index(straddling)]))
    loader = make_loader([str(path)], PLAIN)
    read = {key for batch in loader for key in batch.keys}
    assert loader.stats["skipped"] == 1
    assert sorted(read) == complete and straddling not in read
    with pytest.raises((ValueError, RuntimeError), match="cut.tar"):
        list(make_loader([str(path)], dataclasses.replace(PLAIN, strict=True)))


def test_worker_batches_in_shared_memory_match_the_in_process_ones(shards):
    cfg = dataclasses.replace(PLAIN, batch_size=2, shardshuffle=False)

    def by_window(c):
        out = {}
        for b in make_loader(shard_urls(shards), c):
            assert b.left.dtype == torch.float32 and 0 <= float(b.left.min()) <= float(b.left.max()) <= 1
            for i, key in enumerate(b.keys):
                out[key, b.frames[i]] = (b.left[i].clone(), b.right[i].clone())
        return out

    local, workers = by_window(cfg), by_window(dataclasses.replace(cfg, num_workers=2))
    assert local.keys() == workers.keys() and len(local) == len(all_windows())  # includes partial batches
    assert all(torch.equal(local[k][v], workers[k][v]) for k in local for v in (0, 1))
