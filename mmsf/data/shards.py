"""Deterministic WebDataset shard sets: the layout, the index, verification, raw-KITTI clips.

A shard set is a directory::

    DIR/shard-000000.tar ... shard-NNNNNN.tar
    DIR/index.json   {"format": "mmsf-shards-v1", "shards": [{"name", "samples": [keys], "num_samples",
                      "bytes", "sha256", "member_crc32": {"<key>.<field>": crc}}], "num_samples",
                      "num_shards", ...writer-specific fields}

Integrity on read: the lazy reader (``mmsf.data.shard_reader``) checks a tar's size against ``bytes``
when it opens it and the CRC-32 of every member it reads against ``member_crc32`` (indexes written
before that field existed are read unchecked). ``verify_shards`` re-hashes whole tars (sha256).

Determinism: same samples and seed give byte-identical tars. The tars are written by
``mmsf.data.tar_writer`` (byte-identical to webdataset's ``TarWriter``: USTAR/PAX, fixed mtime, uid/gid
0, fixed user/group names, mode 0444, fields of a sample in sorted order). Samples are spread over the
shards round-robin along one seeded permutation of all samples, so every shard mixes drives and a small
shuffle buffer suffices. The set is written into a temporary sibling directory and renamed into place.

Raw frames are stored as their original bytes, memory-mapped (``map_frame``), checked by a CRC walk
(``png_size``), never re-encoded.
"""

from __future__ import annotations

import hashlib
import json
import logging
import struct
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

# TAR_MTIME, TAR_USER, map_frame, write_tar: re-exported (other modules and tests import them from here)
from mmsf.data.tar_writer import (  # noqa: F401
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
from mmsf.utils.io import atomic_write_json, read_json

log = logging.getLogger(__name__)

FORMAT = "mmsf-shards-v1"
SHARD_PATTERN = "shard-%06d.tar"
INDEX_NAME = "index.json"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def prepare_out_dir(out_dir: Path) -> None:
    """Before a shard set is written to ``out_dir``: remove scratch folders of killed earlier runs and
    refuse an ``out_dir`` that holds anything but a shard set (``tar_writer.check_replaceable``)."""
    remove_stale_scratch(Path(out_dir))
    check_replaceable(Path(out_dir), index_name=INDEX_NAME, index_format=FORMAT)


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

    with staging_dir(out_dir, index_name=INDEX_NAME, index_format=FORMAT) as tmp:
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
    """index.json of a shard set, checked for the keys every reader relies on."""
    path = Path(shard_dir) / INDEX_NAME
    index = read_json(path)
    if not isinstance(index, dict) or index.get("format") != FORMAT:
        raise ValueError(f"{path}: not an mmsf shard index (format {FORMAT!r} expected)")
    for key in ("shards", "num_samples"):
        if key not in index:
            raise ValueError(f"{path}: missing key {key!r}")
    for entry in index["shards"]:
        for key in ("name", "samples", "bytes", "sha256"):
            if key not in entry:
                raise ValueError(f"{path}: shard entry {entry.get('name', '?')} lacks {key!r}")
    return index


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
        digest = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                digest.update(block)
        size = path.stat().st_size
        if size != entry["bytes"]:
            problems.append(f"{path}: {size} bytes, index says {entry['bytes']}")
        elif digest.hexdigest() != entry["sha256"]:
            problems.append(f"{path}: sha256 mismatch")
    return problems


# --------------------------------------------------------------------------------------------------
# KITTI raw (and synthetic) clips
#
# Storage scheme: with clip length L (5) and stride S = L - 1 (4), sample k stores the contiguous run
# of frames kS .. kS + 2S - 1 (8 frames; fewer at the end of a drive) and owns the windows starting at
# kS .. kS + S - 1 (offsets 0..S-1 into the run, listed in meta.json "window_starts"). Every L-frame
# window of the drive is owned by exactly one sample, and every frame is stored at most twice. The
# released sampler's 4 phase offsets become the loader's random choice among a sample's windows.
# --------------------------------------------------------------------------------------------------


def clip_runs(num_frames: int, clip_length: int) -> list[tuple[int, int, tuple[int, ...]]]:
    """(first frame, end frame (exclusive), window starts as offsets) of each stored run of a drive."""
    if clip_length < 2:
        raise ValueError(f"clip length must be >= 2, got {clip_length}")
    stride = clip_length - 1
    runs = []
    for first in range(0, num_frames - clip_length + 1, stride):
        end = min(first + 2 * stride, num_frames)
        last_start = min(first + stride - 1, num_frames - clip_length)
        runs.append((first, end, tuple(range(last_start - first + 1))))
    return runs


def calib_record(calib, date: str) -> dict:
    """calib.json content from a ``kitti_raw.Calibration``."""
    return {"k_left": np.asarray(calib.k_left, dtype=float).tolist(),
            "k_right": np.asarray(calib.k_right, dtype=float).tolist(),
            "baseline": float(calib.baseline), "image_size": [int(v) for v in calib.image_size], "date": date}


class FrameSource:
    """Stored bytes of each frame: the original PNG (checked, never re-encoded) or a JPEG transcode.

    ``verify="crc"`` checks PNG structure and chunk CRCs (byte-copy speed); ``"decode"`` decodes every
    frame. Each file is checked once even though it is stored twice. Errors name the path.
    """

    def __init__(self, *, image_format: str, verify: str, jpeg_dir: Path | None = None):
        if image_format not in ("png", "jpg"):
            raise ValueError(f"image format must be 'png' or 'jpg', got {image_format!r}")
        if verify not in ("crc", "decode"):
            raise ValueError(f"verify must be 'crc' or 'decode', got {verify!r}")
        self.image_format, self.verify, self.jpeg_dir = image_format, verify, jpeg_dir
        self._checked: set[Path] = set()

    def _check(self, path: Path, data: bytes, image_size: tuple[int, int]) -> None:
        from mmsf.data.kitti_raw import decode_image

        if self.verify == "decode" or not is_png(data):
            img = decode_image(data, str(path))
            size = (img.shape[1], img.shape[0])
        else:
            size = png_size(data, str(path))
        if tuple(size) != tuple(image_size):
            raise ValueError(f"{path}: image is {size[0]}x{size[1]}, calibration says "
                             f"{image_size[0]}x{image_size[1]}")

    def read(self, path: Path, image_size: tuple[int, int]) -> tuple[bytes | memoryview, str]:
        """(bytes to store (a read-only memory map, see ``map_frame``), extension) of one frame."""
        if self.image_format == "jpg" and path.suffix.lower() == ".png":
            return map_frame(self.jpeg_dir / jpeg_name(path)), "jpg"
        data = map_frame(path)
        ext = "jpg" if path.suffix.lower() in (".jpg", ".jpeg") else "png"
        if ext == "jpg" and self.image_format == "png":
            raise ValueError(f"{path}: source frame is a JPEG; use --image-format jpg to store JPEG frames")
        if path not in self._checked:
            self._check(path, data, image_size)
            self._checked.add(path)
        return data, ext


def jpeg_name(path: Path) -> str:
    """Unique flat name of the JPEG transcode of a frame (drive / camera / frame)."""
    return f"{path.parents[2].name}__{path.parents[1].name}__{path.stem}.jpg"


def transcode_jpeg(task: tuple[str, str, int, tuple[int, int]]) -> None:
    """Decode one PNG frame and write it as JPEG (cv2, 4:2:0 as ImageMagick's default)."""
    import cv2

    src, dst, quality, image_size = task
    try:
        data = Path(src).read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{src}: frame not found") from None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{src}: cannot decode image (truncated or not a PNG)")
    if (img.shape[1], img.shape[0]) != tuple(image_size):
        raise ValueError(f"{src}: image is {img.shape[1]}x{img.shape[0]}, calibration says "
                         f"{image_size[0]}x{image_size[1]}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    if hasattr(cv2, "IMWRITE_JPEG_SAMPLING_FACTOR"):
        params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420]
    ok, buf = cv2.imencode(".jpg", img, params)
    if not ok:
        raise RuntimeError(f"{src}: JPEG encoding failed")
    Path(dst).write_bytes(buf.tobytes())


def plan_raw_samples(*, split, subset: str, root: Path, clip_length: int) -> list[dict]:
    """One plan per stored run: key, drive, date, frames, window_starts, left/right paths."""
    from mmsf.data.kitti_raw import read_drive

    plans = []
    for drive_name in split.drives(subset):
        drive = read_drive(root, drive_name)
        if len(drive.frames) != split.frames[drive_name]:
            raise ValueError(f"{drive.path}: {len(drive.frames)} frames on disk, the split manifest says "
                             f"{split.frames[drive_name]} (re-run `mmsf split`)")
        runs = clip_runs(len(drive.frames), clip_length)
        if not runs:
            raise ValueError(f"{drive.path}: {len(drive.frames)} frames, fewer than one "
                             f"{clip_length}-frame clip")
        for first, end, starts in runs:
            plans.append({"key": f"{drive_name}-{first:010d}", "drive": drive_name, "date": drive.date,
                          "frames": list(drive.frames[first:end]), "window_starts": list(starts),
                          "left": drive.left_paths[first:end], "right": drive.right_paths[first:end]})
    return plans


def write_raw_shards(
    *,
    split_path: Path,
    subset: str,
    root: Path,
    out_dir: Path,
    num_shards: int = 8,
    image_format: str = "png",
    jpeg_quality: int = 92,
    seed: int = 0,
    clip_length: int = 5,
    verify: str = "crc",
    workers: int = 1,
    progress: bool = True,
) -> dict:
    """Shard the ``subset`` drives of a split manifest (see the storage scheme above); return the index."""
    import tempfile
    from multiprocessing import get_context

    from tqdm import tqdm

    from mmsf.data.kitti_raw import parse_calib_cam_to_cam
    from mmsf.data.splits import read_split

    split = read_split(split_path)
    root, out_dir = Path(root), Path(out_dir)
    if not 1 <= jpeg_quality <= 100:
        raise ValueError(f"JPEG quality must be in 1..100, got {jpeg_quality}")
    prepare_out_dir(out_dir)
    plans = plan_raw_samples(split=split, subset=subset, root=root, clip_length=clip_length)
    dates = sorted({p["date"] for p in plans})
    calibs = {d: parse_calib_cam_to_cam(root / d / "calib_cam_to_cam.txt") for d in dates}
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    jpeg_prefix = scratch_name(out_dir, "jpeg") + "-"
    with tempfile.TemporaryDirectory(prefix=jpeg_prefix, dir=out_dir.parent) as jpeg_dir:
        source = FrameSource(image_format=image_format, verify=verify, jpeg_dir=Path(jpeg_dir))
        if image_format == "jpg":
            # Transcode each frame once (it is stored twice); JPEG sources are kept as they are.
            tasks = sorted({(str(p), str(Path(jpeg_dir) / jpeg_name(p)), jpeg_quality,
                             calibs[plan["date"]].image_size)
                            for plan in plans for p in (*plan["left"], *plan["right"]) if p.suffix == ".png"})
            with get_context("spawn").Pool(max(1, workers)) as pool:
                for _ in tqdm(pool.imap_unordered(transcode_jpeg, tasks, chunksize=4), total=len(tasks),
                              desc="jpeg", unit="frame", disable=not progress):
                    pass

        def make_sample(i: int) -> dict:
            plan = plans[i]
            calib = calibs[plan["date"]]
            sample = {"__key__": plan["key"], "calib.json": json_bytes(calib_record(calib, plan["date"]))}
            for view, paths in (("l", plan["left"]), ("r", plan["right"])):
                for t, path in enumerate(paths):
                    data, ext = source.read(path, calib.image_size)
                    sample[f"{view}{t}.{ext}"] = data
            sample["meta.json"] = json_bytes({
                "drive": plan["drive"], "date": plan["date"], "frames": plan["frames"],
                "window_starts": plan["window_starts"], "clip_length": clip_length, "source": "kitti_raw"})
            return sample

        split_sha = hashlib.sha256(Path(split_path).read_bytes()).hexdigest()
        extra = {"kind": "kitti_raw", "subset": subset, "clip_length": clip_length,
                 "run_length": 2 * (clip_length - 1), "image_format": image_format,
                 "split": {"path": str(split_path), "sha256": split_sha},
                 "config": {"jpeg_quality": jpeg_quality, "verify": verify, "shards": num_shards,
                            "seed": seed},
                 "drives": {d: sum(1 for p in plans if p["drive"] == d) for d in split.drives(subset)},
                 "num_windows": sum(len(p["window_starts"]) for p in plans)}
        return write_shard_set(out_dir=out_dir, keys=[p["key"] for p in plans], make_sample=make_sample,
                               num_shards=num_shards, seed=seed, extra=extra, progress=progress)
