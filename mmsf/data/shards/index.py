"""Deterministic WebDataset shard sets: the layout, the index, verification, raw-KITTI clips.

A shard set is a directory::

    DIR/shard-000000.tar ... shard-NNNNNN.tar
    DIR/index.json   {"format": "mmsf-shards-v1", "shards": [{"name", "samples": [keys], "num_samples",
                      "bytes", "sha256", "member_crc32": {"<key>.<field>": crc}}], "num_samples",
                      "num_shards", ...writer-specific fields}

Integrity on read: the lazy reader (``mmsf.data.shards.reader``) checks a tar's size against ``bytes``
when it opens it and the CRC-32 of every member it reads against ``member_crc32`` (indexes written
before that field existed are read unchecked). ``verify_shards`` re-hashes whole tars (sha256).

Determinism: same samples and seed give byte-identical tars. The tars are written by
``mmsf.data.shards.tar_writer`` (byte-identical to webdataset's ``TarWriter``: USTAR/PAX, fixed mtime, uid/gid
0, fixed user/group names, mode 0444, fields of a sample in sorted order). Samples are spread over the
shards round-robin along one seeded permutation of all samples, so every shard mixes drives and a small
shuffle buffer suffices. The set is written into a temporary sibling directory and renamed into place.

Raw frames are stored as their original bytes, memory-mapped (``map_frame``), checked by a CRC walk
(``png_size``), never re-encoded.
"""

from __future__ import annotations

import json
import logging
import struct
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mmsf.data.shards.index_schema import FORMAT, check_index

# TAR_MTIME, TAR_USER, map_frame, write_tar: re-exported (other modules and tests import them from here)
from mmsf.data.shards.tar_writer import (  # noqa: F401
    TAR_MTIME,
    TAR_USER,
    check_replaceable,
    map_frame,
    remove_stale_scratch,
    scratch_name,
    staging_dir,
    write_tar,
    write_tars,
)
from mmsf.utils.io import atomic_write_json, file_sha256, read_json

log = logging.getLogger(__name__)

SHARD_PATTERN = "shard-%06d.tar"
INDEX_NAME = "index.json"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def prepare_out_dir(out_dir: Path, *, kind: str | None) -> None:
    """Before a shard set of ``kind`` is written to ``out_dir``: remove scratch folders of killed earlier
    runs and refuse an ``out_dir`` that holds anything but a shard set of that kind
    (``tar_writer.check_replaceable``)."""
    remove_stale_scratch(Path(out_dir))
    check_replaceable(Path(out_dir), index_name=INDEX_NAME, index_format=FORMAT, index_kind=kind)


def json_bytes(obj) -> bytes:
    """Canonical JSON bytes (sorted keys, no whitespace variation) for tar members."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode("utf-8")


def is_png(data) -> bool:
    """Whether ``data`` (bytes or any buffer, e.g. a memory map) starts with the PNG signature."""
    return bytes(memoryview(data)[: len(PNG_SIGNATURE)]) == PNG_SIGNATURE


def png_size(data: bytes, name: str, *, bit_depth: int | None = 8) -> tuple[int, int]:
    """Check a PNG's structure and every chunk CRC (and its bit depth); return (W, H). Errors name ``name``.

    Catches truncated, corrupted and non-PNG files at byte-copy speed (CRC-32 runs at GB/s), so the
    shard writer can keep the original bytes without decoding them.
    """
    view = memoryview(data)
    if not is_png(view):
        raise ValueError(f"{name}: not a PNG file (bad signature)")
    pos, size, seen_end, total = len(PNG_SIGNATURE), None, False, len(view)
    # encoders write IDAT in 8 KiB chunks (~130 per KITTI frame): keep the per-chunk Python work small
    unpack_from, crc32 = struct.unpack_from, zlib.crc32
    while pos < total:
        if pos + 12 > total:
            raise ValueError(f"{name}: truncated PNG (incomplete chunk at byte {pos})")
        length, ctype = unpack_from(">I4s", view, pos)
        end = pos + 12 + length
        if end > total:
            raise ValueError(f"{name}: truncated PNG (chunk {ctype!r} runs past the end of the file)")
        if crc32(view[pos + 4 : end - 4]) != unpack_from(">I", view, end - 4)[0]:
            raise ValueError(f"{name}: corrupted PNG (CRC mismatch in chunk {ctype!r} at byte {pos})")
        if size is None:
            if ctype != b"IHDR" or length < 13:
                raise ValueError(f"{name}: PNG does not start with an IHDR chunk")
            w, h, depth = unpack_from(">IIB", view, pos + 8)
            if bit_depth is not None and depth != bit_depth:
                raise ValueError(f"{name}: expected a {bit_depth}-bit image, got bit depth {depth}")
            size = (w, h)
        pos = end
        if ctype == b"IEND":
            seen_end = True
            break
    if not seen_end:
        raise ValueError(f"{name}: truncated PNG (no IEND chunk)")
    return size


def assign_shards(num_samples: int, num_shards: int, seed: int) -> list[list[int]]:
    """Sample indices per shard: round-robin along a seeded permutation (balanced, drives mixed)."""
    if num_shards < 1:
        raise ValueError(f"the number of shards must be >= 1, got {num_shards}")
    order = np.random.default_rng(seed).permutation(num_samples)
    return [[int(i) for i in order[j::num_shards]] for j in range(num_shards)]


def write_shard_set(
    *,
    out_dir: Path,
    keys: list[str],
    make_sample: Callable[[int], dict],
    num_shards: int,
    seed: int,
    extra: dict,
    progress: bool = True,
) -> dict:
    """Write ``len(keys)`` samples (``make_sample(i)`` -> the sample dict of ``keys[i]``) as a shard set.

    ``num_shards`` is lowered to the number of samples when there are fewer (an empty shard would
    starve a DDP rank); ``extra`` goes into index.json. Returns the index. ``make_sample`` is called
    from ``tar_writer.PARALLEL_SHARDS`` threads at once (different samples), so it must not keep
    unguarded state. Every tar is fsynced before the index names it.
    """
    out_dir = Path(out_dir)
    if not keys:
        raise ValueError(f"{out_dir}: no samples to write")
    if len(set(keys)) != len(keys):
        raise ValueError(f"{out_dir}: duplicate sample keys")
    bad = [k for k in keys if "." in k]
    if bad:
        raise ValueError(f"{out_dir}: sample keys must not contain dots (webdataset splits at them): "
                         f"{bad[:3]}")
    if num_shards > len(keys):
        log.warning("%s: %d shards requested for %d samples; writing %d shards", out_dir, num_shards,
                    len(keys), len(keys))
    groups = assign_shards(len(keys), min(num_shards, len(keys)), seed)

    def checked_sample(i: int) -> dict:
        sample = make_sample(i)
        if sample["__key__"] != keys[i]:
            raise RuntimeError(f"sample {i}: key {sample['__key__']} != {keys[i]}")
        return sample

    kind = extra.get("kind")
    with staging_dir(out_dir, index_name=INDEX_NAME, index_format=FORMAT, index_kind=kind) as tmp:
        crcs: list[dict[str, int]] = []
        written = write_tars(directory=tmp, groups=groups, make_sample=checked_sample,
                             name_pattern=SHARD_PATTERN, desc=f"shard {out_dir.name}", progress=progress,
                             member_crc32=crcs)
        entries = [{"name": SHARD_PATTERN % j, "samples": [keys[i] for i in group], "num_samples": len(group),
                    "bytes": size, "sha256": digest, "member_crc32": crc}
                   for j, (group, (size, digest), crc) in enumerate(zip(groups, written, crcs, strict=True))]
        index = {"format": FORMAT, **extra, "num_samples": len(keys), "num_shards": len(entries),
                 "requested_shards": num_shards, "seed": seed, "shards": entries}
        atomic_write_json(tmp / INDEX_NAME, index)
    return index


def read_index(shard_dir: str | Path) -> dict:
    """index.json of a shard set, every field's type checked (``index_schema.check_index``): a bad
    index is a ValueError naming the file and the field."""
    path = Path(shard_dir) / INDEX_NAME
    return check_index(read_json(path), str(path))


def _listed_tars(shard_dir: Path) -> list[tuple[dict, Path]]:
    """(index entry, tar path) of every shard index.json lists, in index order."""
    return [(entry, shard_dir / entry["name"]) for entry in read_index(shard_dir)["shards"]]


def shard_urls(shard_dir: str | Path) -> list[str]:
    """Paths of the tars of a shard set, in index order; a listed tar that is missing is an error."""
    shard_dir = Path(shard_dir)
    urls = []
    for _, path in _listed_tars(shard_dir):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: shard listed in {shard_dir / INDEX_NAME} is missing")
        urls.append(str(path))
    return urls


def verify_shards(shard_dir: str | Path) -> list[str]:
    """Problems found by re-hashing every tar against index.json (empty list = intact)."""
    problems = []
    for entry, path in _listed_tars(Path(shard_dir)):
        if not path.is_file():
            problems.append(f"{path}: missing")
            continue
        digest = file_sha256(path)
        size = path.stat().st_size
        if size != entry["bytes"]:
            problems.append(f"{path}: {size} bytes, index says {entry['bytes']}")
        elif digest != entry["sha256"]:
            problems.append(f"{path}: sha256 mismatch")
    return problems


def calib_record(calib, date: str) -> dict:
    """calib.json content from a ``kitti_raw.Calibration``."""
    return {"k_left": np.asarray(calib.k_left, dtype=float).tolist(),
            "k_right": np.asarray(calib.k_right, dtype=float).tolist(),
            "baseline": float(calib.baseline), "image_size": [int(v) for v in calib.image_size], "date": date}
