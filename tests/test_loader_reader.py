"""The lazy local tar reader and the recycled worker buffers, on real shards."""

from __future__ import annotations

import dataclasses
import tarfile
from pathlib import Path

import pytest
import torch
import webdataset as wds
from test_shard_fixtures import make_train_shards, one_torch_thread

from mmsf.data.loading.batch import ClipBatch
from mmsf.data.loading.buffers import SLOTS_PER_WORKER, BufferPool, SlotTracker
from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import make_loader
from mmsf.data.shards import reader as shard_reader
from mmsf.data.shards.index import shard_urls

A, B, C = (f"2011_09_26_drive_000{i}_sync" for i in (1, 2, 3))

single_thread = pytest.fixture(autouse=True)(one_torch_thread)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return make_train_shards(tmp_path_factory.mktemp("reader"), train={A: 13, B: 9}, val={C: 5}, num_shards=2)


def test_lazy_samples_equal_plain_webdataset_samples(shards):
    urls = shard_urls(shards)
    plain = list(wds.WebDataset(urls, shardshuffle=False))
    lazy = list(shard_reader.iter_samples(iter(urls), on_error=lambda exc, url: pytest.fail(f"{url}: {exc}")))
    assert len(lazy) == len(plain) == 5
    for ours, theirs in zip(lazy, plain):
        assert set(ours) == set(theirs) - {"__local_path__"}
        assert all(ours[k] == theirs[k] for k in ours)
    file_urls = [f"file://{u}" for u in urls]
    assert [s["__key__"] for s in shard_reader.iter_samples(iter(file_urls), on_error=pytest.fail)] == \
        [s["__key__"] for s in plain]


def test_only_the_fields_a_window_needs_are_read(shards, monkeypatch):
    sizes = {}
    read_bytes = []
    real_read, real_view = shard_reader._TarFile.read, shard_reader._TarFile.view

    def counting_read(self, offset, size, name):
        read_bytes.append(size)
        return real_read(self, offset, size, name)

    def counting_view(self, offset, size, name):
        read_bytes.append(size)
        return real_view(self, offset, size, name)

    url = shard_urls(shards)[0]
    with tarfile.open(url) as tar:
        for m in tar.getmembers():
            sizes[m.name] = m.size
    monkeypatch.setattr(shard_reader._TarFile, "read", counting_read)
    monkeypatch.setattr(shard_reader._TarFile, "view", counting_view)
    cfg = LoaderConfig(height=32, width=96, frames=5, windows="first", shardshuffle=False)
    batches = list(make_loader([url], cfg))
    assert batches
    images = {n: s for n, s in sizes.items() if n.split(".")[1][0] in "lr"}
    stored = len(images) / len(batches)  # l and r images per sample
    assert stored > 10  # 8-frame runs: more frames are stored than a 5-frame window uses
    assert len(read_bytes) == len(batches) * (10 + 2)  # 5 left + 5 right images, calib.json, meta.json
    assert sum(read_bytes) < sum(sizes.values())


def test_a_tar_cut_inside_a_member_is_an_unreadable_shard(shards, tmp_path):
    data = Path(shard_urls(shards)[0]).read_bytes()
    cut = tmp_path / "cut.tar"
    cut.write_bytes(data[:5000])
    errors = []
    samples = list(shard_reader.iter_samples(iter([str(cut)]), on_error=lambda e, u: errors.append((e, u))))
    assert samples == [] and len(errors) == 1 and errors[0][1] == str(cut)
    missing = tmp_path / "missing.tar"
    list(shard_reader.iter_samples(iter([str(missing)]), on_error=lambda e, u: errors.append((e, u))))
    assert isinstance(errors[1][0], FileNotFoundError) and errors[1][1] == str(missing)


def _batch(left, right) -> ClipBatch:
    return ClipBatch(left=left, right=right, k_left=torch.eye(3)[None], k_right=torch.eye(3)[None],
                     baseline=torch.ones(1), keys=["k"])


def test_pool_reuses_a_slot_only_when_every_tensor_of_its_batch_is_gone():
    # In a real run the consumer's tensors map the worker's shared memory separately; clones stand in
    # for those mappings here (the pool keeps its own buffers alive, as a worker does).
    tracker = SlotTracker(num_workers=1)
    pool = BufferPool(tracker.flags[0], (1, 2, 3, 4, 5))
    slot, left, right = pool.acquire()
    mine = _batch(left.clone(), right.clone())
    tracker.hold(0, slot, mine)
    view = mine.left[0, 1]  # the user keeps a view of the batch
    del mine
    tracker.sweep()
    second, left2, right2 = pool.acquire()
    assert second != slot and int(tracker.flags[0, slot]) == 1
    mine2 = _batch(left2.clone(), right2.clone())
    tracker.hold(0, second, mine2)
    del view
    tracker.sweep()
    assert int(tracker.flags[0, slot]) == 0 and int(tracker.flags[0, second]) == 1  # mine2 still alive
    again, left3, _ = pool.acquire()
    assert again == slot and left3.data_ptr() == left.data_ptr()
    held = [pool.acquire() for _ in range(SLOTS_PER_WORKER)]
    assert [s for s, _, _ in held][-1] == -1  # every slot busy: a fresh untracked buffer, never a wait


def test_batches_the_user_keeps_are_never_overwritten_by_workers(shards):
    cfg = LoaderConfig(height=24, width=64, windows="all", shardshuffle=False, num_workers=2)
    kept, seen = [], {}
    loader = make_loader(shard_urls(shards), cfg)
    for i, batch in enumerate(loader):
        seen[batch.keys[0], batch.frames[0]] = batch.left.clone()
        if i % 3 == 0:
            kept.append((batch, batch.left.clone(), batch.right.clone()))
    assert len(seen) == 9 + 5
    assert loader.stats["recycled_batches"] > 0  # some batches were written into recycled buffers
    assert all(torch.equal(b.left, left) and torch.equal(b.right, right) for b, left, right in kept)
    local = {(b.keys[0], b.frames[0]): b.left for b in make_loader(shard_urls(shards),
                                                                    dataclasses.replace(cfg, num_workers=0))}
    assert local.keys() == seen.keys() and all(torch.equal(local[k], seen[k]) for k in local)


@pytest.mark.parametrize("num_workers", [0, 2])
def test_uint8_output_normalised_on_the_device_equals_the_float_output(shards, num_workers):
    cfg = LoaderConfig(height=24, width=64, crop_hw=(30, 90), augment=True, photometric_p=1.0, batch_size=2,
                       shuffle_buffer=3, seed=5, windows="all", shardshuffle=False, num_workers=num_workers)
    floats = list(make_loader(shard_urls(shards), cfg))
    levels = list(make_loader(shard_urls(shards), dataclasses.replace(cfg, output="uint8")))
    assert len(floats) == len(levels) > 3
    for f, u in zip(floats, levels):
        assert u.left.dtype == torch.uint8 and u.tables.shape == (len(u.keys), 3, 256)
        assert f.tables is None and f.normalised() is f
        n = u.to("cpu").normalised()
        assert n.tables is None and n.left.dtype == torch.float32 and n.keys == f.keys
        assert torch.equal(n.left, f.left) and torch.equal(n.right, f.right)  # bit-identical
        assert torch.equal(n.k_left, f.k_left)
    assert any(not torch.equal(u.tables[0], u.tables[1]) for u in levels)  # per-clip photometric draws


def test_views_equal_reads_and_a_member_past_the_end_is_named(shards, tmp_path):
    url = shard_urls(shards)[0]
    sample = next(shard_reader.local_samples(url))
    names = [n for n in sample if not n.startswith("__")]
    assert all(bytes(sample.view(n)) == sample[n] for n in names)
    # a tar cut inside the last sample's last member: headers parse, the member is past the end
    data = Path(url).read_bytes()
    with tarfile.open(url) as tar:
        last = tar.getmembers()[-1]
    cut = tmp_path / "cut.tar"
    cut.write_bytes(data[: last.offset_data + last.size // 2])
    tar_file = shard_reader._TarFile(str(cut))
    with pytest.raises(shard_reader.TruncatedMember, match=r"k\.field: member truncated"):
        tar_file.view(last.offset_data, last.size, "k.field")
