"""Is the process that left a scratch folder or lock behind still alive? Only answerable "here".

A PID means something only inside one PID namespace of one boot of one machine: the same number on a
shared file system may be a live writer in another container, on another node, or from before a
reboot. So every name or record that carries a PID also carries an *origin*: a short hash of the
hostname, the kernel's boot id (``/proc/sys/kernel/random/boot_id``) and the PID namespace
(``readlink /proc/self/ns/pid``). ``holder_is_gone`` says a holder is dead only when its origin is
this process's origin and no process has its PID; anything else (another origin, a PID that exists,
a reused PID) counts as alive, so at worst a leftover is kept, never a live folder removed.

Names: ``holder_token()`` -> ``"<pid>.<origin>"`` (12 hex digits), e.g. ``4711.3fa2c09b1d7e``.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import logging
import os
import re
import socket
from collections.abc import Iterator
from pathlib import Path

log = logging.getLogger(__name__)

TOKEN_RE = re.compile(r"(\d+)\.([0-9a-f]{12})")


def _read_first_line(path: str) -> str:
    try:
        with open(path, encoding="ascii") as fh:
            return fh.readline().strip()
    except OSError:  # not Linux, or /proc not mounted: the hostname is all there is
        return ""


@functools.cache
def origin_fields() -> tuple[str, str, str]:
    """(hostname, boot id, PID namespace) of this process; empty strings where not available."""
    try:
        pid_ns = os.readlink("/proc/self/ns/pid")
    except OSError:
        pid_ns = ""
    return socket.gethostname(), _read_first_line("/proc/sys/kernel/random/boot_id"), pid_ns


def origin() -> str:
    """12 hex digits identifying (host, boot, PID namespace): where this process's PIDs mean something."""
    return hashlib.sha256("\0".join(origin_fields()).encode("utf-8")).hexdigest()[:12]


def holder_token(pid: int | None = None) -> str:
    """``"<pid>.<origin>"`` of this process (or of ``pid`` in this process's namespace)."""
    return f"{os.getpid() if pid is None else pid}.{origin()}"


def pid_exists(pid: int) -> bool:
    """Whether a process ``pid`` exists in this PID namespace (another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        return True
    return True


def holder_is_gone(pid: int, holder_origin: str) -> bool:
    """True only when the holder ran here (same host, boot and PID namespace) and ``pid`` is dead.

    Another origin, our own PID, or a PID that exists (its own, or reused): False (treat as alive).
    """
    if holder_origin != origin() or pid <= 0 or pid == os.getpid():
        return False
    return not pid_exists(pid)


def describe_holder() -> str:
    """One line for a lock file: who holds it (read back into messages of those who wait)."""
    host, _, _ = origin_fields()
    return f"pid {os.getpid()} on {host or '?'} ({holder_token()})"


@contextlib.contextmanager
def exclusive_lock(lock_path: Path, *, what: str) -> Iterator[None]:
    """Hold ``fcntl.flock`` on ``lock_path`` for the block; a second holder waits (logging who holds it).

    The kernel drops the lock when its holder dies, so a killed run never leaves it held; the file's
    text only names the holder for the waiting run's message.
    """
    lock_path = Path(lock_path)
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a+") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "?"
            log.warning("%s: another %s (%s) is writing here; waiting for it to finish", lock_path.parent,
                        what, holder)
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        fh.seek(0)
        fh.truncate()
        fh.write(describe_holder() + "\n")
        fh.flush()
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
