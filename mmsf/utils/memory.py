"""Keep freed heap memory in the process instead of handing it back to the kernel after every step.

PyTorch's CPU allocator is the C library's ``malloc``. With glibc's defaults a freed block of a few MB
(a feature map) is unmapped or trimmed off the heap, and the next step's tensor of the same size
page-faults the memory back in, zero-filled, 4 KiB at a time: one forward pass of the 5-frame network
at 128x416 takes 13,000-15,000 minor page faults, a few hundred once freed memory is kept, and a
self-supervised training step at 64x208 about 55,000 against 9,000. ``bench/memory.py`` measures what
that is worth in time (forward and training step, with and without, side by side).

``keep_freed_memory`` raises glibc's mmap and trim thresholds with ``mallopt`` so that freed blocks
stay in the heap for reuse (what jemalloc or tcmalloc, the allocators PyTorch's CPU tuning guide
suggests, do by default). The price: the process keeps its peak heap until it exits. It is a no-op
off glibc, and ``MMSF_KEEP_FREED_MEMORY=0`` turns it off.
"""

from __future__ import annotations

import ctypes
import os
import sys

ENV_VARIABLE = "MMSF_KEEP_FREED_MEMORY"
# glibc malloc.h
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
# Blocks up to this size come from the heap rather than a private mapping (glibc accepts up to 32 MiB
# on 64-bit builds that cap it, more on others); the heap top is never trimmed.
MMAP_THRESHOLDS = (1 << 30, 32 << 20)
TRIM_THRESHOLD = (1 << 31) - 1


def _glibc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None)  # the C library this process runs on
    except OSError:
        return None
    if not hasattr(libc, "gnu_get_libc_version") or not hasattr(libc, "mallopt"):
        return None  # musl and others: no glibc tunables
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    libc.mallopt.restype = ctypes.c_int
    return libc


def keep_freed_memory() -> bool:
    """Tune glibc malloc to keep freed memory (see the module docstring); True when it took effect."""
    if os.environ.get(ENV_VARIABLE, "1").strip() in ("0", "false", "no", "off"):
        return False
    libc = _glibc()
    if libc is None:
        return False
    mmap_ok = any(libc.mallopt(M_MMAP_THRESHOLD, value) == 1 for value in MMAP_THRESHOLDS)
    trim_ok = libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    return mmap_ok and trim_ok
