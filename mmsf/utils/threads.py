"""CPU thread settings that degrade gracefully on a shared machine.

PyTorch's CPU build runs its intra-op pool on OpenMP. With the default wait policy an idle OpenMP
thread spins for a while before it sleeps, so two processes whose thread counts add up to more than
the cores spend much of their time spinning against each other (a conv benchmark measured 72 ms
alone and 470 ms beside two other 2-thread processes). ``OMP_WAIT_POLICY=PASSIVE`` makes waiting
threads sleep at once; it must be in the environment before the OpenMP runtime loads (before
``import torch``), which is why the ``mmsf`` command line sets it first thing.

``configure_cpu_threads`` sizes torch's intra-op pool: the number the user asked for, or by default
every usable core (the CPU affinity; DDP ranks on one node split them evenly). The default never looks
at the machine's load: the optimizer's vectorised kernels round chunk tails differently for different
thread counts, so a count taken from the load would make the same command train a different model on a
busier day. ``"auto"`` opts into the load-adaptive count: ``free_cores`` estimates how many of this
process's cores are not busy with other runnable tasks, sampling the kernel's count of running tasks.
"""

from __future__ import annotations

import logging
import os
import time

log = logging.getLogger(__name__)

WAIT_POLICY_VARIABLE = "OMP_WAIT_POLICY"


def set_passive_wait_policy() -> None:
    """Make idle OpenMP threads sleep instead of spinning (kept if the user set the variable)."""
    os.environ.setdefault(WAIT_POLICY_VARIABLE, "PASSIVE")


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _running_tasks(stat_path: str) -> int | None:
    try:
        with open(stat_path, encoding="ascii") as f:
            for line in f:
                if line.startswith("procs_running "):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def free_cores(*, samples: int = 5, interval_s: float = 0.05, stat_path: str = "/proc/stat") -> int:
    """Usable cores minus the other runnable tasks (median of ``samples`` readings), at least 1.

    Without ``/proc/stat`` (not Linux) every usable core counts as free.
    """
    cores = usable_cores()
    readings = []
    for i in range(samples):
        running = _running_tasks(stat_path)
        if running is None:
            return cores
        readings.append(max(0, running - 1))  # this process's own thread is one of them
        if i + 1 < samples:
            time.sleep(interval_s)
    busy = sorted(readings)[len(readings) // 2]
    return max(1, min(cores, cores - busy))


AUTO = "auto"


def parse_threads(value: int | str | None) -> int | str | None:
    """A ``--threads`` value: a positive int, ``"auto"`` or None (the default); anything else is an error."""
    if value is None or value == AUTO:
        return value
    try:
        threads = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"--threads must be a positive number or {AUTO!r}, got {value!r}") from None
    if threads <= 0:
        raise ValueError(f"--threads must be positive, got {threads}")
    return threads


def choose_cpu_threads(requested: int | str | None) -> int:
    """The intra-op thread count for ``requested`` (see ``parse_threads``), without setting it."""
    requested = parse_threads(requested)
    if isinstance(requested, int):
        return requested
    local_ranks = int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1)
    if local_ranks > 1:
        # DDP ranks (torchrun) split the node's cores evenly and never measure the load: replicas must run
        # with one thread count, because the optimizer's vectorised kernels round the chunk tails
        # differently for different counts and the replicas' weights would drift apart bit by bit.
        if requested == AUTO:
            log.info("--threads auto: DDP ranks split the node's cores evenly instead of measuring the load")
        return max(1, usable_cores() // local_ranks)
    if requested == AUTO:
        threads = free_cores()
        if threads < usable_cores():
            log.info("CPU: %d of %d cores busy with other work; torch uses %d threads (--threads auto)",
                     usable_cores() - threads, usable_cores(), threads)
        return threads
    return usable_cores()


def configure_cpu_threads(requested: int | str | None) -> int:
    """Set torch's intra-op thread count to ``choose_cpu_threads(requested)``. Returns it."""
    import torch  # noqa: PLC0415  (here: mmsf.cli imports this module and must start without torch)

    threads = choose_cpu_threads(requested)
    torch.set_num_threads(threads)
    return threads
