"""The run folder of ``mmsf train`` and ``mmsf finetune``: one writer, nothing but a run, one thread count.

Besides what ``fit`` writes (``RUN_FILES``)::

    OUT/.lock      names the one process writing the run (mmsf.utils.lock): a second run into OUT
                   fails at once, naming the holder; a killed run's lock is taken over when provably dead
    OUT/run.json   {"threads": N, "threads_requested": ...}: torch's CPU thread count of the run, written
                   when the run starts at step 0; a resume reuses it (a different explicit --threads is
                   refused), because a different count gives different (not bit-identical) weights

A folder that holds anything else (say a user's own ``config.yaml`` and notes) is not taken as a run
folder: training there would overwrite the user's files, so it is refused before anything is written.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path

import torch

from mmsf.training.distributed import DistInfo, all_gather_objects
from mmsf.training.fit import CHECKPOINTS, RUN_FILES, RUN_INFO, STALE, refuse_existing_run
from mmsf.training.run_checkpoints import resume_candidates
from mmsf.utils.io import atomic_write_json, read_json
from mmsf.utils.lock import LOCK_NAME, folder_lock
from mmsf.utils.threads import choose_cpu_threads, parse_threads

log = logging.getLogger(__name__)

OURS = frozenset({*RUN_FILES, STALE, LOCK_NAME, RUN_INFO})
# Names that a user's folder may hold too: alone they do not make a folder a run of ours.
AMBIGUOUS = frozenset({"config.yaml", "learning_curve.png"})


def _is_our_temporary(name: str) -> bool:
    """The temporary file of an atomic write or of the lock (``.NAME.<random>.tmp[.png]``) a crash left."""
    return name.startswith(".") and ".tmp" in name and any(
        name.startswith(f".{ours}.") or name.startswith(f"{ours}.") for ours in OURS)


def check_run_folder(out_dir: Path) -> None:
    """Refuse an ``out_dir`` that exists and holds files that are not (all) a run of ours."""
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise ValueError(f"{out_dir}: --out must be a folder, this is a file")
    names = {p.name for p in out_dir.iterdir() if not _is_our_temporary(p.name)}
    foreign = sorted(names - OURS)
    if foreign or (names and names <= AMBIGUOUS):
        shown = ", ".join((foreign or sorted(names))[:5])
        raise ValueError(f"{out_dir}: not an mmsf run folder (it holds {shown}, and no run of ours: no "
                         f"{RUN_INFO}, {CHECKPOINTS}/ or train log); refusing to write a run into it, which "
                         "would overwrite files there: pass an empty or new --out")


@contextlib.contextmanager
def hold_run_folder(out_dir: Path, *, info: DistInfo, what: str) -> Iterator[None]:
    """Check ``out_dir`` and hold its lock for the block. Call on every rank: rank 0 checks and locks,
    the others get its outcome (its failure too, so that no rank waits for a rank that gave up)."""
    error, failure = None, None
    with contextlib.ExitStack() as stack:
        if info.is_main:
            try:
                check_run_folder(out_dir)
                stack.enter_context(folder_lock(out_dir, what=what))
            except (OSError, ValueError, RuntimeError) as exc:
                error, failure = exc, f"{type(exc).__name__}: {exc}"
        failure = all_gather_objects(failure, info=info)[0]
        if error is not None:
            raise error
        if failure is not None:
            raise RuntimeError(f"rank 0 could not take {out_dir}: {failure}")
        yield


def settle_threads(out_dir: Path, *, requested: int | str | None, resume: bool, info: DistInfo) -> int:
    """Set torch's CPU thread count of the run in ``out_dir``; -> it.

    A run that starts at step 0 uses ``choose_cpu_threads(requested)`` and records it in ``run.json``. A
    resume (a checkpoint to continue from) reuses the recorded count; an explicit ``--threads`` that
    differs from it is refused, since the resumed run would no longer match an uninterrupted one.
    """
    requested = parse_threads(requested)
    refuse_existing_run(out_dir, resume=resume)  # before run.json of that run is overwritten
    info_path = out_dir / RUN_INFO
    resuming = resume and bool(resume_candidates(out_dir / CHECKPOINTS))
    record = read_json(info_path) if resuming and info_path.exists() else {}
    if not isinstance(record, dict):
        raise ValueError(f"{info_path}: expected a JSON object with 'threads', got {type(record).__name__}")
    recorded = record.get("threads")
    if recorded is not None:
        if not isinstance(recorded, int) or recorded <= 0:
            raise ValueError(f"{info_path}: 'threads' must be a positive integer, got {recorded!r}")
        if isinstance(requested, int) and requested != recorded:
            raise ValueError(
                f"{info_path}: this run trains with {recorded} CPU threads, --threads {requested} would make "
                f"the resumed run differ from an uninterrupted one; pass --threads {recorded} (or leave "
                "--threads out to reuse it), or start a new run in another --out")
        if requested != recorded:
            log.info("resuming with the run's %d CPU threads (recorded in %s)", recorded, info_path)
        threads = recorded
    else:
        threads = choose_cpu_threads(requested)
        if info.is_main:
            atomic_write_json(info_path, {"threads": threads, "threads_requested": requested})
    torch.set_num_threads(threads)
    return threads
