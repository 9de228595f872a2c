"""Deterministic WebDataset shard sets: writing, the index, verification.

A shard set is a directory::

    DIR/shard-000000.tar ... shard-NNNNNN.tar
    DIR/index.json   {"format": "mmsf-shards-v1", "shards": [{"name", "samples": [keys], "num_samples",
                      "bytes", "sha256"}], "num_samples", "num_shards", ...writer-specific fields}

Determinism: same samples and seed give byte-identical tars. Members are written by webdataset's
``TarWriter`` (USTAR, fixed mtime, uid/gid 0, fixed user/group names, mode 0444), fields of a sample in
sorted order, samples in a seeded permutation order. Samples are spread over the shards round-robin
along one seeded permutation of all samples, so every shard mixes drives and a small shuffle buffer
suffices. The set is written into a temporary sibling directory and renamed into place.

Speed (bench/shard.py): ``write_tar`` writes the same bytes as ``TarWriter`` directly (patched USTAR
headers, one write per member) and hashes what it writes in a second thread; raw frames are memory
maps of the source files (no copy before the CRC walk, the write and the sha256); the next sample is
read in a third thread; ``PARALLEL_SHARDS`` shards are written at once (one sha256 stream runs on one
core); each tar is flushed to disk as it grows. None of this changes a byte of the output.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import mmap
import os
import queue
import shutil
import struct
import tarfile
import threading
import zlib
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from pathlib import Path

import numpy as np

from mmsf.utils.io import atomic_write_json, read_json

log = logging.getLogger(__name__)

FORMAT = "mmsf-shards-v1"
SHARD_PATTERN = "shard-%06d.tar"
INDEX_NAME = "index.json"
# 2000-01-01T00:00:00Z: any fixed value makes the tars reproducible; 0 upsets some tar tools.
TAR_MTIME = 946684800.0
TAR_USER = "mmsf"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Shards written at once by ``write_shard_set``: one stream (reader, writer and sha256 threads) keeps
# up to ~1.5 cores busy; 2 streams on the 2-core dev machine were 10-30 % faster than 1 (bench/shard.py).
# More cores get more streams (untested beyond 2 cores; the disk caps it eventually, hence at most 8).
PARALLEL_SHARDS = max(2, min(8, (os.cpu_count() or 2) // 2))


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


class _HashingSink:
    """Unbuffered writer that hashes what it writes in a second thread (hashlib releases the GIL on
    large buffers, so hashing overlaps the writes and the reading of the next frames).

    Small pieces (tar headers, JSON, padding) are gathered into ~1 MiB writes; large members go to
    the file as they are (no copy). One sha256 over exactly the written byte sequence.
    """

    SMALL = 1 << 16
    GATHER = 1 << 20

    def __init__(self, fh):
        self._fh = fh
        self._pending = bytearray()
        self.bytes = 0
        self._digest = hashlib.sha256()
        # bounded: at most ~32 buffers (a few samples) wait for the hasher
        self._queue: queue.Queue = queue.Queue(maxsize=32)
        self._thread = threading.Thread(target=self._hash, name="shard-sha256", daemon=True)
        self._thread.start()

    def _hash(self) -> None:
        while (chunk := self._queue.get()) is not None:
            self._digest.update(chunk)

    def _emit(self, data) -> None:
        view = memoryview(data)
        done = 0
        while done < len(view):
            done += self._fh.write(view[done:])
        self._queue.put(data)
        self.bytes += len(view)

    def write(self, data) -> None:
        if len(data) >= self.SMALL:
            self.flush()
            self._emit(data)
        else:
            self._pending += data
            if len(self._pending) >= self.GATHER:
                self.flush()

    def flush(self) -> None:
        if self._pending:
            self._emit(bytes(self._pending))
            self._pending = bytearray()

    def finish(self) -> str:
        """Flush, stop the hasher and return the hex digest."""
        self.flush()
        self._queue.put(None)
        self._thread.join()
        return self._digest.hexdigest()

    def abandon(self) -> None:
        self._pending = bytearray()
        self._queue.put(None)
        self._thread.join()


class _Writeback:
    """Flushes a file being written to disk every ``STEP`` bytes, from a thread.

    Without it the kernel keeps a shard's pages dirty until the final fsync, which then waits for the
    whole tar (a quarter of the bench's wall time); flushing as it goes overlaps the disk with the
    CPU work (sha256, CRC walk) and keeps the dirty page cache small on multi-GB shards.
    """

    STEP = 32 << 20

    def __init__(self, fd: int):
        self._fd, self._wake, self._done, self._error = fd, threading.Event(), False, None
        self._thread = threading.Thread(target=self._run, name="shard-writeback", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        datasync = getattr(os, "fdatasync", os.fsync)  # macOS has no fdatasync
        while True:
            self._wake.wait()
            self._wake.clear()
            if self._done:
                return
            try:
                datasync(self._fd)
            except OSError as exc:  # raised by close(); the caller's final fsync would fail as well
                self._error = exc
                return

    def kick(self) -> None:
        self._wake.set()

    def close(self) -> None:
        self._done = True
        self._wake.set()
        self._thread.join()
        if self._error is not None:
            raise self._error


def _tarfile_member_header(name: str, size: int) -> bytes:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = size, TAR_MTIME, 0o444
    info.uname = info.gname = TAR_USER
    return info.tobuf(tarfile.DEFAULT_FORMAT, tarfile.ENCODING, "surrogateescape")


# tarfile's header for a short ASCII name: a constant PAX block (the float mtime is recorded as
# "mtime=946684800.0", as webdataset's TarWriter does) + a USTAR block in which only the name, size and
# checksum fields vary. Patching those is ~15x cheaper than tobuf (which was 3 % of the writer's CPU);
# test_shard_raw pins the result to tobuf's.
_TEMPLATE = _tarfile_member_header("x", 0)
_PAX_PREFIX, _USTAR_TEMPLATE = _TEMPLATE[: -tarfile.BLOCKSIZE], _TEMPLATE[-tarfile.BLOCKSIZE :]


def tar_member_header(name: str, size: int) -> bytes:
    """The header webdataset's ``TarWriter(user=group=TAR_USER, mtime=TAR_MTIME)`` writes for a member:
    tarfile's default format (PAX), mode 0444, uid/gid 0."""
    if not name.isascii() or not 0 < len(name) <= tarfile.LENGTH_NAME or not 0 <= size < 8**11:
        return _tarfile_member_header(name, size)  # PAX path/size records: leave them to tarfile
    block = bytearray(_USTAR_TEMPLATE)
    block[: tarfile.LENGTH_NAME] = name.encode("ascii").ljust(tarfile.LENGTH_NAME, tarfile.NUL)
    block[124:136] = b"%011o\0" % size
    block[148:156] = b" " * 8  # the checksum counts its own field as spaces
    block[148:155] = b"%06o\0" % sum(block)
    return _PAX_PREFIX + block


def write_tar(path: Path, samples: Iterable[dict], *, sync: bool = True) -> tuple[int, str]:
    """Write ``samples`` (dicts of ``__key__`` + ``field -> bytes``) into one tar; return (bytes, sha256).

    Byte-identical to webdataset's ``TarWriter`` (fields of a sample in sorted order, keys starting
    with "_" dropped, 512-byte blocks, two zero blocks, padded to 10 KiB records), written directly:
    tarfile's stream mode copies every member through 10 KiB records. ``sync``: flush to disk as the
    tar grows (``_Writeback``) and fsync before returning.
    """
    offset = flushed = 0
    with open(path, "wb", buffering=0) as fh:
        sink = _HashingSink(fh)
        writeback = _Writeback(fh.fileno()) if sync else None
        try:
            for sample in samples:
                if "__key__" not in sample:
                    raise ValueError("object must contain a __key__")
                key = sample["__key__"]
                for name in sorted(sample):
                    if name[0] == "_":
                        continue
                    data = sample[name]
                    if not isinstance(data, (bytes, bytearray, memoryview)):
                        raise ValueError(f"{key}.{name} doesn't map to bytes ({type(data)})")
                    size = memoryview(data).nbytes
                    header = tar_member_header(f"{key}.{name}", size)  # > 512 bytes for long names
                    sink.write(header)
                    sink.write(data)
                    pad = -size % tarfile.BLOCKSIZE
                    if pad:
                        sink.write(tarfile.NUL * pad)
                    offset += len(header) + size + pad
                if writeback is not None and offset - flushed >= writeback.STEP:
                    writeback.kick()
                    flushed = offset
            offset += 2 * tarfile.BLOCKSIZE
            sink.write(tarfile.NUL * (2 * tarfile.BLOCKSIZE + (-offset % tarfile.RECORDSIZE)))
            digest = sink.finish()
        except BaseException:
            sink.abandon()
            raise
        finally:
            if writeback is not None:
                writeback.close()
        if sync:
            os.fsync(fh.fileno())
    return sink.bytes, digest


def fsync_path(path: Path) -> None:
    """fsync a closed file (Linux flushes the inode's dirty pages whichever descriptor asks)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def prefetch(items: Iterable, depth: int = 2) -> Iterator:
    """Iterate ``items`` in a background thread, ``depth`` ahead (file reads and CRC checks release
    the GIL, so the next sample is read while the current one is written and hashed)."""
    buffer: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def run() -> None:
        try:
            for item in items:
                if stop.is_set():
                    return
                buffer.put((item, None))
        except BaseException as exc:  # re-raised in the consumer
            buffer.put((None, exc))
            return
        buffer.put((done, None))

    thread = threading.Thread(target=run, name="shard-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item, exc = buffer.get()
            if exc is not None:
                raise exc
            if item is done:
                return
            yield item
    finally:
        stop.set()
        while thread.is_alive():  # unblock a producer waiting on a full queue
            with contextlib.suppress(queue.Empty):
                buffer.get(timeout=0.05)
        thread.join()


@contextlib.contextmanager
def staging_dir(out_dir: Path):
    """A temporary sibling of ``out_dir``; on success it replaces ``out_dir`` (old set removed)."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}"
    if out_dir.exists():
        os.replace(out_dir, old)
    os.replace(tmp, out_dir)
    shutil.rmtree(old, ignore_errors=True)


class _Cancelled(Exception):
    """Raised inside a shard still being written once another shard has failed."""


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
    from ``PARALLEL_SHARDS`` threads at once (different samples), so it must not keep unguarded state.
    """
    from tqdm import tqdm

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
    stop, bar_lock = threading.Event(), threading.Lock()
    bar = tqdm(total=len(keys), desc=f"shard {out_dir.name}", unit="clip", disable=not progress)

    def write_one(j: int, tmp: Path) -> dict:
        name = SHARD_PATTERN % j

        def samples():
            for i in groups[j]:
                if stop.is_set():
                    raise _Cancelled
                sample = make_sample(i)
                if sample["__key__"] != keys[i]:
                    raise RuntimeError(f"sample {i}: key {sample['__key__']} != {keys[i]}")
                yield sample
                with bar_lock:  # updated from several shards' reader threads
                    bar.update(1)

        # fsync before the shard counts as written: every tar is durable before the index names it
        size, digest = write_tar(tmp / name, prefetch(samples()), sync=True)
        return {"name": name, "samples": [keys[i] for i in groups[j]], "num_samples": len(groups[j]),
                "bytes": size, "sha256": digest}

    with staging_dir(out_dir) as tmp, bar:
        # Several shards in flight: the sha256 of one tar stream runs on one core at a time, so a
        # second stream (its own reader, writer and hasher threads) keeps the other core busy, and
        # one shard's fsync overlaps the others' writing. Each tar's bytes do not depend on timing.
        with ThreadPoolExecutor(PARALLEL_SHARDS, thread_name_prefix="shard-writer") as pool:
            futures = [pool.submit(write_one, j, tmp) for j in range(len(groups))]
            try:
                wait(futures, return_when=FIRST_EXCEPTION)
            finally:  # on the first failure (or an interrupt) the shards still running stop early
                if not all(f.done() and f.exception() is None for f in futures):
                    stop.set()
                    for future in futures:
                        future.cancel()
        failed = [f.exception() for f in futures if not f.cancelled() and f.exception() is not None]
        real = [exc for exc in failed if not isinstance(exc, _Cancelled)]
        if failed:
            raise (real or failed)[0]  # the lowest-numbered shard's own error, not a cancellation
        entries = [f.result() for f in futures]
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


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: frame not found") from None


def map_frame(path: Path) -> bytes | memoryview:
    """The bytes of a frame file as a read-only memory map (empty files as ``b""``).

    Why not ``read_bytes``: the CRC walk, the tar write and the sha256 then all read the page cache
    directly, without copying every frame (twice: each is stored twice) into freshly allocated memory;
    that copy and its page faults were a fifth of the writer's CPU time. The map lives as long as the
    returned view (CPython frees it when the sample is written and hashed). Inputs must not be
    truncated while the writer runs (a mapped page past the new end raises SIGBUS); a file that is
    already truncated is an ordinary short buffer that the PNG check reports with its path.
    """
    if os.name != "posix":
        return _read_bytes(path)
    try:
        fh = open(path, "rb")  # noqa: SIM115 (closed right after mapping; the map keeps no descriptor)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: frame not found") from None
    with fh:
        if os.fstat(fh.fileno()).st_size == 0:
            return b""  # an empty file cannot be mapped
        # MAP_POPULATE builds the page table in one go instead of one fault per 4 KiB page
        flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
        return memoryview(mmap.mmap(fh.fileno(), 0, flags=flags, prot=mmap.PROT_READ))


def jpeg_name(path: Path) -> str:
    """Unique flat name of the JPEG transcode of a frame (drive / camera / frame)."""
    return f"{path.parents[2].name}__{path.parents[1].name}__{path.stem}.jpg"


def transcode_jpeg(task: tuple[str, str, int, tuple[int, int]]) -> None:
    """Decode one PNG frame and write it as JPEG (cv2, 4:2:0 as ImageMagick's default)."""
    import cv2

    src, dst, quality, image_size = task
    data = _read_bytes(Path(src))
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
    plans = plan_raw_samples(split=split, subset=subset, root=root, clip_length=clip_length)
    dates = sorted({p["date"] for p in plans})
    calibs = {d: parse_calib_cam_to_cam(root / d / "calib_cam_to_cam.txt") for d in dates}
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{out_dir.name}.jpeg-", dir=out_dir.parent) as jpeg_dir:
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
