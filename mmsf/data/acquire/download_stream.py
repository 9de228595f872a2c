"""Streaming half of the download stage: buffers in flight, sha256 and write + CRC on helper threads.

``Pipeline`` takes the body of one archive in preallocated 1 MiB buffers that the reader fills
with ``readinto`` (no bytes object per chunk) and hands each filled buffer, in order, to two helper
threads: one feeds sha256, the other feeds the inline zip CRC check (``zip_stream``) and writes the
bytes to the ``.part`` file. sha256, zlib.crc32 and write() release the GIL, so this work runs beside
the next network read instead of after it. ``scan_file`` is the one-pass read of a file already on
disk (a partial from an earlier run, an archive put in place by hand) through the same checks.
Why this shape: measured in bench/download.py (buffer size, buffer count and the thread split).
"""

from __future__ import annotations

import os
import queue
import threading
from pathlib import Path

from mmsf.data.acquire.zip_stream import ZipStreamCheck

# Buffer size, measured (bench/download.py, 2 shared cores): 1 MiB beat 256 KiB and 4 MiB clearly;
# the buffers in flight (4 MiB) stay in cache between recv, sha256, crc32 and write, 16 MiB do not.
CHUNK_BYTES = 1 << 20
NUM_BUFFERS = 4  # per archive in flight: reading one while the helper threads work on the others


class Pipeline:
    """Hands filled buffers to two helper threads, in order: one hashes, one writes and CRC-checks.

    sha256, zlib.crc32 and write() all release the GIL, so they run beside the next network read
    (and beside each other) instead of after it; sha256, the slowest per byte, gets a thread of
    its own. A buffer returns to the free pool once both threads are done with it; buffers are
    preallocated and filled with readinto, so no bytes object is made per chunk.
    """

    def __init__(self, *, fd: int, hasher, zipcheck: ZipStreamCheck | None):
        self._fd, self._hasher, self._zipcheck = fd, hasher, zipcheck
        self._free: queue.Queue = queue.Queue()
        for _ in range(NUM_BUFFERS):
            self._free.put(bytearray(CHUNK_BYTES))
        self._lock = threading.Lock()
        self._pending: dict[int, int] = {}  # id(buffer) -> helper threads still using it
        self.error: BaseException | None = None
        self._queues = [queue.Queue(), queue.Queue()]
        self._threads = [threading.Thread(target=self._run, args=(q, fn), daemon=True)
                         for q, fn in zip(self._queues, (self._hash, self._write))]
        for thread in self._threads:
            thread.start()

    def _hash(self, view) -> None:
        self._hasher.update(view)

    def _write(self, view) -> None:
        if self._zipcheck is not None:
            self._zipcheck.feed(view)  # in file order: this thread also does the writes
        while view:  # os.write may write less than asked
            view = view[os.write(self._fd, view):]

    def _run(self, work: queue.Queue, fn) -> None:
        while (item := work.get()) is not None:
            buf, n = item
            try:
                if self.error is None:
                    fn(memoryview(buf)[:n])
            except BaseException as exc:  # surfaced to the reader thread in buffer()/close()
                self.error = exc
            self.release(buf)

    def buffer(self) -> bytearray:
        if self.error is not None:
            raise self.error
        return self._free.get()

    def submit(self, buf: bytearray, n: int) -> None:
        with self._lock:
            self._pending[id(buf)] = len(self._queues)
        for work in self._queues:
            work.put((buf, n))

    def release(self, buf: bytearray) -> None:
        with self._lock:
            left = self._pending.get(id(buf), 1) - 1
            if left:
                self._pending[id(buf)] = left
                return
            self._pending.pop(id(buf), None)
        self._free.put(buf)

    def close(self) -> None:
        for work in self._queues:
            work.put(None)
        for thread in self._threads:
            thread.join()
        if self.error is not None:
            raise self.error


def scan_file(path: Path, *, hasher, zipcheck: ZipStreamCheck | None) -> int:
    """Feed the bytes of ``path`` through ``hasher`` (and ``zipcheck``) in one read; returns the length."""
    buf = bytearray(CHUNK_BYTES)
    view, total = memoryview(buf), 0
    with open(path, "rb", buffering=0) as fh:
        if hasattr(os, "posix_fadvise"):  # one front-to-back pass: let the kernel read ahead far
            os.posix_fadvise(fh.fileno(), 0, 0, os.POSIX_FADV_SEQUENTIAL)
        while n := fh.readinto(view):
            hasher.update(view[:n])
            if zipcheck is not None:
                zipcheck.feed(view[:n])
            total += n
    return total
