"""Curated WSVD shards: byte-identical across runs, readable by plain webdataset and make_loader."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import torch
import webdataset as wds
from wsvd_fixtures import curated

from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import make_loader
from mmsf.data.shards.index import shard_urls, verify_shards


def _digests(shards):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(shards.glob("*.tar"))}


def test_shards_are_byte_identical_across_two_runs(tmp_path_factory):
    first, report_a = curated(tmp_path_factory, name="a")
    second, report_b = curated(tmp_path_factory, name="b")
    assert first != second
    assert _digests(first) == _digests(second) and len(_digests(first)) == 2
    assert (first / "index.json").read_bytes() == (second / "index.json").read_bytes()
    assert report_a == report_b
    assert verify_shards(first) == []


def test_plain_webdataset_reads_every_sample(tmp_path_factory):
    shards, report = curated(tmp_path_factory)
    index = json.loads((shards / "index.json").read_text())
    samples = list(wds.WebDataset(shard_urls(shards), shardshuffle=False))
    assert len(samples) == index["num_samples"] == report["num_samples"] == 3
    for sample in samples:
        assert "." not in sample["__key__"]
        meta, calib = json.loads(sample["meta.json"]), json.loads(sample["calib.json"])
        assert meta["source"] == "wsvd" and meta["frames"] == list(range(0, 28, 4))
        assert meta["window_starts"] == [0, 2] and meta["clip_length"] == 5
        views = sorted(k for k in sample if k[0] in "lr")
        assert views == sorted(f"{v}{t}.jpg" for v in "lr" for t in range(7))
        assert set(calib) == {"k_left", "k_right", "baseline", "image_size", "date"}
        assert calib["baseline"] == 0.54 and calib["k_left"] == calib["k_right"]
        assert sample["l0.jpg"][:2] == b"\xff\xd8"  # JPEG


def test_make_loader_yields_every_sequence_with_scaled_intrinsics(tmp_path_factory):
    shards, report = curated(tmp_path_factory)
    cfg = LoaderConfig(height=32, width=48, windows="all", shardshuffle=False, strict=True)
    batches = list(make_loader(shard_urls(shards), cfg))
    assert len(batches) == report["num_windows"] == 6
    for batch in batches:
        assert batch.left.shape == (1, 5, 3, 32, 48) and batch.right.shape == (1, 5, 3, 32, 48)
        assert torch.isfinite(batch.left).all() and batch.left.min() >= 0 and batch.left.max() <= 1
        assert batch.frames[0] in ((0, 4, 8, 12, 16), (8, 12, 16, 20, 24))
        size = (88, 52) if batch.keys[0].startswith("letterbox") else (96, 64)
        # f = 700 px at the stored size, scaled to the network size by the loader (its exact
        # convention maps pixel centres 0 and W-1 onto 0 and W'-1)
        assert np.isclose(float(batch.k_left[0, 0, 0]), 700 * 47 / (size[0] - 1), rtol=1e-4)
        assert np.isclose(float(batch.k_left[0, 1, 1]), 700 * 31 / (size[1] - 1), rtol=1e-4)
