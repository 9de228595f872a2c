"""Fast, deterministic tar writing for shard sets: the bytes of webdataset's ``TarWriter``, written faster.

What: ``write_tar`` writes samples (dicts of ``__key__`` + ``field -> bytes``) into one tar and returns
its size and sha256; ``write_tars`` writes several such tars at once; ``map_frame`` hands input files
to it without a copy; ``prefetch`` builds the next sample in a thread.

Byte identity: the output equals, byte for byte, what ``webdataset.TarWriter(user=group=TAR_USER,
mtime=TAR_MTIME, encoder=False)`` writes for the same samples (tarfile's default PAX format, mode 0444,
uid/gid 0, fields of a sample in sorted order, keys starting with "_" dropped, two zero blocks, padded
to 10 KiB records). tests/test_shard_raw.py pins it: each shard against ``TarWriter``'s output, and the
patched member header against ``tarfile``'s for 500+ names and sizes.

Why not ``TarWriter`` itself: tarfile's stream mode copies every member through 10 KiB records and
builds every header with ``tobuf``; the writer here patches a cached header template (~15x cheaper),
writes large members with one unbuffered write each, hashes them in a second thread (hashlib releases
the GIL), flushes the file to disk as it grows (``_Writeback``) and runs ``PARALLEL_SHARDS`` tars at
once (one sha256 stream keeps one core busy). None of this changes a byte of the output.

Measured (bench/shard.py: 200 KITTI-sized PNGs, 212 MB in, 400 MB of tars, 4 shards; 2 cores shared
with other users, so 5 runs of 7 interleaved repeats each): the durable set (fsynced tars + index) at
350-530 MB/s of input PNGs (median of the runs' medians 386), 0.54-0.70x a plain read + write + fsync
of every PNG (which writes half the bytes); 0.56-0.69 s CPU, all threads.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import mmap
import os
import queue
import re
import shutil
import tarfile
import threading
import zlib
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from pathlib import Path

from tqdm import tqdm

from mmsf.utils.liveness import TOKEN_RE, holder_is_gone, holder_token

log = logging.getLogger(__name__)

# 2000-01-01T00:00:00Z: any fixed value makes the tars reproducible; 0 upsets some tar tools.
TAR_MTIME = 946684800.0
TAR_USER = "mmsf"
# Tars written at once by ``write_tars``: one stream (reader, writer and sha256 threads) keeps up to
# ~1.5 cores busy; 2 streams on the 2-core dev machine were 10-30 % faster than 1 (bench/shard.py).
# More cores get more streams (untested beyond 2 cores; the disk caps it eventually, hence at most 8).
PARALLEL_SHARDS = max(2, min(8, (os.cpu_count() or 2) // 2))


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: frame not found") from None


def map_frame(path: Path) -> bytes | memoryview:
    """The bytes of a frame file (input of ``write_tar``) as a read-only memory map (``b""`` if empty).

    Why not ``read_bytes``: the CRC walk, the tar write and the sha256 then all read the page cache
    directly, without copying every frame (twice: each is stored twice) into freshly allocated memory;
    that copy and its page faults were a fifth of the writer's CPU time. Reading into a pool of reused
    buffers instead (no SIGBUS, below) measured 15-25 % slower in bench/shard.py (the memcpy, and the
    pool's ~100 buffers per stream in flight being faulted in first), so the map stays. The map lives
    as long as the returned view (CPython frees it when the sample is written and hashed). Inputs must
    not be truncated while the writer runs: a mapped page past the new end raises SIGBUS, which kills
    the process without naming the file; a file that is already truncated is an ordinary short buffer
    that the PNG check reports with its path.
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


def write_tar(path: Path, samples: Iterable[dict], *, sync: bool = True,
              member_crc32: dict[str, int] | None = None) -> tuple[int, str]:
    """Write ``samples`` (dicts of ``__key__`` + ``field -> bytes``) into one tar; return (bytes, sha256).

    Byte-identical to webdataset's ``TarWriter`` (see the module docstring), written directly.
    ``sync``: flush to disk as the tar grows (``_Writeback``) and fsync before returning.
    ``member_crc32``: filled with the CRC-32 of every member's data (``"<key>.<field>" -> crc``), which
    the index records so that the reader can check exactly the members it reads (3.7 GB/s here, ~4x
    cheaper than sha256; it catches every burst error up to 32 bits, i.e. any flipped digit).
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
                    if member_crc32 is not None:
                        member_crc32[f"{key}.{name}"] = zlib.crc32(data)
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


# Names a shard set's folder may hold: what ``write_shard_set`` writes (the tars and index.json).
_OWN_NAME = re.compile(r"^shard-\d{6}\.tar$")
# Siblings a writer of ``out_dir`` creates while it runs: ``.<out>.<kind>-<pid>.<origin>[-<random>]``
# (``mmsf.utils.liveness.holder_token``: the pid is only trusted where it was taken).
_SCRATCH_KINDS = ("tmp", "old", "jpeg", "frames")


def scratch_name(out_dir: Path, kind: str) -> str:
    """The name (prefix) of this process's scratch sibling of ``out_dir`` (see ``remove_stale_scratch``)."""
    if kind not in _SCRATCH_KINDS:
        raise ValueError(f"unknown scratch kind {kind!r}")
    return f".{Path(out_dir).name}.{kind}-{holder_token()}"


def remove_stale_scratch(out_dir: Path) -> list[Path]:
    """Remove the scratch siblings of ``out_dir`` (``.<name>.tmp-<pid>.<origin>`` ...) whose process is gone.

    A killed writer (SIGKILL, power loss) cannot clean up after itself; the next run does. Only folders
    made on this host, boot and PID namespace whose process no longer exists are removed
    (``liveness.holder_is_gone``): another container's or node's folders on a shared file system, and
    those of a running (or pid-reusing) process, are left alone. Returns what was removed.
    """
    out_dir = Path(out_dir)
    stem = rf"^\.{re.escape(out_dir.name)}\.(?:{'|'.join(_SCRATCH_KINDS)})-"
    pattern = re.compile(stem + rf"{TOKEN_RE.pattern}(?:-.*)?$")
    legacy = re.compile(stem + r"\d+(?:-.*)?$")  # older versions: a bare pid, no origin
    removed = []
    if not out_dir.parent.is_dir():
        return removed
    for entry in sorted(out_dir.parent.iterdir()):
        m = pattern.match(entry.name)
        if m is None:
            if legacy.match(entry.name):
                log.warning("%s: scratch folder of an older mmsf run whose host cannot be told; left alone "
                            "(remove it by hand when no run is writing %s)", entry, out_dir)
            continue
        if not holder_is_gone(int(m.group(1)), m.group(2)):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        log.warning("%s: removed the scratch folder of an earlier run (process %s is gone)", entry,
                    m.group(1))
        removed.append(entry)
    return removed


def check_replaceable(out_dir: Path, *, index_name: str, index_format: str, index_kind: str | None) -> None:
    """Raise unless ``out_dir`` is absent, empty, or a shard set this writer made (so replacing it loses
    nothing the user put there): only ``shard-NNNNNN.tar`` files and an ``index_name`` of ``index_format``
    whose ``kind`` is ``index_kind`` (a raw-clip set is never replaced by a KITTI 2015 set, nor the
    other way round: a mistyped ``--out`` would lose hours of sharding).

    A folder holding tars but no index is accepted: Snakemake deletes a rule's declared output (the
    index) before it reruns the rule.
    """
    out_dir = Path(out_dir)
    hint = "remove it yourself if it can go, or choose another --out"
    if not out_dir.exists() and not out_dir.is_symlink():
        return
    if out_dir.is_symlink() or not out_dir.is_dir():
        raise FileExistsError(f"{out_dir}: exists and is not a folder; refusing to replace it ({hint})")
    foreign = []
    for entry in sorted(out_dir.iterdir()):
        if entry.name == index_name and entry.is_file() and not entry.is_symlink():
            try:
                index = json.loads(entry.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                index = None
            if not isinstance(index, dict) or index.get("format") != index_format:
                raise FileExistsError(f"{entry}: not an index written by mmsf ({index_format!r} expected); "
                                      f"refusing to replace {out_dir} ({hint})")
            if index.get("kind") != index_kind:
                raise FileExistsError(f"{entry}: {out_dir} holds a shard set of kind {index.get('kind')!r}; "
                                      f"refusing to replace it with one of kind {index_kind!r} ({hint})")
        elif not (_OWN_NAME.match(entry.name) and entry.is_file() and not entry.is_symlink()):
            foreign.append(entry.name)
    if foreign:
        raise FileExistsError(f"{out_dir}: holds {len(foreign)} file(s) that are not part of an mmsf shard "
                              f"set (e.g. {foreign[:3]}); refusing to replace it ({hint})")


@contextlib.contextmanager
def staging_dir(out_dir: Path, *, index_name: str, index_format: str, index_kind: str | None):
    """A temporary sibling of ``out_dir``; on success it replaces ``out_dir`` (old set removed).

    Only a folder this writer made may be replaced (``check_replaceable``, checked on entry and again
    just before the swap); scratch folders of killed earlier runs are removed first.
    """
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_scratch(out_dir)
    check_replaceable(out_dir, index_name=index_name, index_format=index_format, index_kind=index_kind)
    tmp = out_dir.parent / scratch_name(out_dir, "tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
        check_replaceable(out_dir, index_name=index_name, index_format=index_format, index_kind=index_kind)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = out_dir.parent / scratch_name(out_dir, "old")
    if out_dir.exists():
        os.replace(out_dir, old)
    os.replace(tmp, out_dir)
    shutil.rmtree(old, ignore_errors=True)


class _Cancelled(Exception):
    """Raised inside a tar still being written once another tar has failed."""


def write_tars(
    *,
    directory: Path,
    groups: list[list[int]],
    make_sample: Callable[[int], dict],
    name_pattern: str,
    desc: str,
    progress: bool = True,
    member_crc32: list[dict[str, int]] | None = None,
) -> list[tuple[int, str]]:
    """Write tar ``j`` (``directory / (name_pattern % j)``) from ``make_sample(i)`` for ``i`` in
    ``groups[j]``, in order, ``PARALLEL_SHARDS`` tars at once; return (bytes, sha256) per tar.

    Every tar is fsynced before this returns. ``make_sample`` is called from several threads at once
    (different samples), so it must not keep unguarded state. The first failure stops the other tars
    early and is raised (the lowest-numbered tar's own error, not a cancellation). ``member_crc32``: a
    list that receives one ``{member: crc32}`` per tar (see ``write_tar``).
    """
    if member_crc32 is not None:
        member_crc32[:] = [{} for _ in groups]
    stop, bar_lock = threading.Event(), threading.Lock()
    bar = tqdm(total=sum(map(len, groups)), desc=desc, unit="clip", disable=not progress)

    def write_one(j: int) -> tuple[int, str]:
        def samples():
            for i in groups[j]:
                if stop.is_set():
                    raise _Cancelled
                yield make_sample(i)
                with bar_lock:  # updated from several tars' reader threads
                    bar.update(1)

        crcs = None if member_crc32 is None else member_crc32[j]
        return write_tar(Path(directory) / (name_pattern % j), prefetch(samples()), sync=True,
                         member_crc32=crcs)

    # Several tars in flight: the sha256 of one tar stream runs on one core at a time, so a second
    # stream (its own reader, writer and hasher threads) keeps the other core busy, and one tar's
    # fsync overlaps the others' writing. Each tar's bytes do not depend on timing.
    with bar, ThreadPoolExecutor(PARALLEL_SHARDS, thread_name_prefix="shard-writer") as pool:
        futures = [pool.submit(write_one, j) for j in range(len(groups))]
        try:
            wait(futures, return_when=FIRST_EXCEPTION)
        finally:  # on the first failure (or an interrupt) the tars still running stop early
            if not all(f.done() and f.exception() is None for f in futures):
                stop.set()
                for future in futures:
                    future.cancel()
    failed = [f.exception() for f in futures if not f.cancelled() and f.exception() is not None]
    real = [exc for exc in failed if not isinstance(exc, _Cancelled)]
    if failed:
        raise (real or failed)[0]
    return [f.result() for f in futures]
