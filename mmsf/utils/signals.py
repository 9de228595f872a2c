"""SIGTERM as an exception, so a terminated run cleans up like an interrupted one.

Python's default SIGTERM action ends the process at once: no ``finally`` runs, and a writer's temporary
file (``predictions.h5``'s ``.tmp``, a half-written JSON's) stays behind. Batch schedulers (Slurm,
Snakemake's ``--keep-going`` cancellation, ``timeout``) stop jobs with SIGTERM, so the commands that
write such files turn it into ``SystemExit(143)`` (128 + 15, the shell's code for it) for their run.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


class Terminated(SystemExit):
    """Raised in the main thread when the process receives SIGTERM (exit status 143)."""


# Inside ``sigterm_deferred`` blocks the handler only records the signal; the block's end raises it.
_deferring = 0
_pending: int | None = None


def _raise_terminated(signum, frame) -> None:
    global _pending
    if _deferring:
        _pending = 128 + signum
        return
    raise Terminated(128 + signum)


@contextlib.contextmanager
def sigterm_deferred() -> Iterator[None]:
    """For the block, a SIGTERM under ``sigterm_raises`` is held back and raised as ``Terminated`` when
    the block ends. For calls into C code that turns an exception raised inside it into another error
    (h5py makes a TypeError of it while it writes an attribute), so the run still ends with 143. Only
    the main thread, where the handler runs, defers; in other threads the block is a no-op."""
    global _deferring, _pending
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
    if not _deferring and _pending is not None:
        code, _pending = _pending, None
        raise Terminated(code)


@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """For the block, SIGTERM raises ``Terminated`` in the main thread (elsewhere: a no-op, Python only
    lets the main thread install handlers); the previous handler comes back afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
