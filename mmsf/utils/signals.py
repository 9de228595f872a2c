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


def _raise_terminated(signum, frame) -> None:
    raise Terminated(128 + signum)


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
