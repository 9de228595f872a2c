"""One writer per folder: a lock file that names its holder and survives a crash safely.

``folder_lock(dir)`` creates ``dir/.lock`` holding a JSON record of the process that holds it::

    {"pid": 123, "host": "node7", "boot_id": "...", "pid_namespace": "pid:[4026531836]",
     "start_ticks": 991, "command": "mmsf train ...", "since": "2026-12-25T03:04:31Z"}

The file appears complete or not at all (written to a temporary name, then ``os.link``-ed, which fails
when the lock exists, also on NFS). It is removed when the block ends. A holder killed with SIGKILL
leaves it behind; the next writer takes such a lock over only when it can prove the holder dead: same
host, same boot, same PID namespace (a PID means nothing elsewhere), and that PID no longer runs (or runs
a process started at another time, i.e. a reused PID). Anything it cannot prove - another host, a
container with its own PID namespace, an unreadable record - is refused, with the command that removes
the lock once the user has checked that its holder is gone. Checking and taking over happen under an
``flock`` of the folder itself, so two processes never both take over one stale lock.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import logging
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from mmsf.utils.liveness import origin_fields, pid_exists

log = logging.getLogger(__name__)

LOCK_NAME = ".lock"


class FolderLocked(RuntimeError):
    """The folder is held by another writer (alive, or not provably dead)."""


def _read(path: str) -> str | None:
    try:
        with open(path, encoding="utf-8") as fh:
            return fh.read().strip()
    except OSError:
        return None


def _start_ticks(pid: int) -> int | None:
    """The start time of process ``pid`` in clock ticks since boot (field 22 of /proc/PID/stat), or None."""
    stat = _read(f"/proc/{pid}/stat")
    if stat is None:
        return None
    fields = stat.rsplit(")", 1)[-1].split()  # the command name in parentheses may hold spaces
    try:
        return int(fields[19])
    except (IndexError, ValueError):
        return None


def identity() -> dict:
    """This process as a lock record names it (host, boot and PID namespace as ``mmsf.utils.liveness``)."""
    host, boot_id, pid_namespace = origin_fields()
    return {"pid": os.getpid(), "host": host, "boot_id": boot_id or None,
            "pid_namespace": pid_namespace or None, "start_ticks": _start_ticks(os.getpid())}


def _process_gone(pid: int, start_ticks: int | None) -> bool:
    """Whether ``pid`` (in this PID namespace) no longer runs the process that started at ``start_ticks``."""
    if not pid_exists(pid):
        return True
    stat = _read(f"/proc/{pid}/stat")
    if stat is not None and stat.rsplit(")", 1)[-1].split()[:1] == ["Z"]:
        return True  # exited, not yet reaped by its parent
    now = _start_ticks(pid)
    return start_ticks is not None and now is not None and now != start_ticks


def stale_reason(holder: dict) -> str | None:
    """Why ``holder`` is provably dead (the lock may be taken over), or None when that cannot be shown."""
    me = identity()
    if any(holder.get(key) != me[key] or me[key] is None for key in ("host", "boot_id", "pid_namespace")):
        return None
    pid = holder.get("pid")
    if not isinstance(pid, int) or pid <= 0 or pid == me["pid"]:
        return None
    if _process_gone(pid, holder.get("start_ticks")):
        return f"its holder (pid {pid} on {holder['host']}) is no longer running"
    return None


def _describe(holder: dict | None) -> str:
    if holder is None:
        return "an unreadable lock record"
    return (f"pid {holder.get('pid')} on host {holder.get('host')} (pid namespace "
            f"{holder.get('pid_namespace')}, since {holder.get('since')}: {holder.get('command')})")


def _load(path: Path) -> dict | None:
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return record if isinstance(record, dict) else None


@contextlib.contextmanager
def _folder_flock(folder: Path) -> Iterator[None]:
    """A short exclusive ``flock`` of the folder: one process at a time checks and takes over the lock."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the flock


def _try_acquire(folder: Path, record: dict, *, what: str) -> tuple[bool, dict | None]:
    """Create the lock holding ``record``; -> (acquired, the current holder's record when not)."""
    path = folder / LOCK_NAME
    fd, tmp = tempfile.mkstemp(prefix=f"{LOCK_NAME}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(record, fh, sort_keys=True)
            fh.write("\n")
        with _folder_flock(folder):
            try:
                os.link(tmp, path)
                return True, None
            except FileExistsError:
                pass
            holder = _load(path)
            reason = _legacy_reason(path) if holder is None else stale_reason(holder)
            if reason is None:
                return False, holder
            log.warning("%s: taking over the lock of an earlier %s: %s", path, what, reason)
            os.replace(tmp, path)
            return True, None
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def _legacy_reason(path: Path) -> str | None:
    """Earlier mmsf versions kept ``.lock`` (its holder's PID, or nothing) and held it by ``flock`` alone:
    such a file that no process holds locked is free to take."""
    try:
        text = path.read_bytes()
    except OSError:
        return None
    if len(text) > 32 or not text.strip().isdigit() and text.strip():
        return None
    with open(path, "rb") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return None
    return "it is the lock file of an earlier mmsf version, and not held"


def _release(folder: Path, record: dict) -> None:
    path = folder / LOCK_NAME
    with _folder_flock(folder):
        if _load(path) == record:  # never remove a lock that is no longer ours
            path.unlink()


def _refusal(folder: Path, holder: dict | None, *, what: str) -> FolderLocked:
    path = folder / LOCK_NAME
    return FolderLocked(
        f"{folder}: another {what} is writing here ({_describe(holder)}); one writer per folder. If that "
        f"process is gone (it ran on another host or in another container, so this one cannot tell), "
        f"remove the lock by hand: rm {path}")


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike, *, what: str, wait: bool = False,
                poll_s: float = 0.2) -> Iterator[Path]:
    """Hold ``folder/.lock`` for the block (creating ``folder``); yields the lock's path.

    Held by a live process: ``wait=False`` raises FolderLocked at once, naming the folder and the holder;
    ``wait=True`` logs that once and waits for it to go. A holder that cannot be shown alive or dead
    (another host or PID namespace, an unreadable record) is always refused: waiting could last forever.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    record = {**identity(), "command": " ".join(sys.argv)[:300],
              "since": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")}
    waited = False
    while True:
        acquired, holder = _try_acquire(folder, record, what=what)
        if acquired:
            break
        me = identity()
        provably_alive = holder is not None and holder.get("pid") != me["pid"] and all(
            holder.get(k) == me[k] and me[k] is not None for k in ("host", "boot_id", "pid_namespace"))
        if not wait or not provably_alive:
            raise _refusal(folder, holder, what=what)
        if not waited:
            log.warning("%s: another %s (pid %s) is writing here; waiting for it to finish", folder, what,
                        holder.get("pid"))
            waited = True
        time.sleep(poll_s)
    try:
        yield folder / LOCK_NAME
    finally:
        _release(folder, record)
