"""Process-group setup from the torchrun environment, and small collective helpers.

torchrun sets ``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE``, ``MASTER_ADDR`` and ``MASTER_PORT`` for each
worker. Without them (a plain ``mmsf train``) everything runs as a single process with rank 0 and
no process group. The backend is gloo on CPU and nccl on CUDA. On failure torchrun restarts *all*
workers, so the trainer resumes from the latest checkpoint on every start (``--resume``).
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from mmsf.utils.device import resolve_device


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits in the job."""

    rank: int
    local_rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise RuntimeError(f"environment variable {name}={value!r} is not an integer") from None


def init_distributed(*, device_choice: str) -> DistInfo:
    """Read the torchrun environment, pick the device and (if WORLD_SIZE > 1) init the process group."""
    world_size = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    device = resolve_device(device_choice, local_rank=local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world_size > 1 and not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        kwargs = {"device_id": device} if backend == "nccl" else {}
        # A long timeout: rank 0 may spend minutes in validation or checkpointing while others wait.
        dist.init_process_group(
            backend=backend,
            rank=rank,
            world_size=world_size,
            timeout=datetime.timedelta(minutes=60),
            **kwargs,
        )
    return DistInfo(rank=rank, local_rank=local_rank, world_size=world_size, device=device)


def shutdown_distributed() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    if info.distributed:
        if info.device.type == "cuda":
            dist.barrier(device_ids=[info.device.index])
        else:
            dist.barrier()


def all_reduce_sum(values: Mapping[str, float], *, info: DistInfo) -> dict[str, float]:
    """Sum scalars over ranks in one collective. Every rank must pass the same keys."""
    keys = sorted(values)
    if not info.distributed or not keys:
        return {k: float(values[k]) for k in keys}
    tensor = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=info.device)
    dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return dict(zip(keys, tensor.tolist()))


def all_reduce_mean(values: Mapping[str, float], *, info: DistInfo) -> dict[str, float]:
    """Mean of logged scalars over ranks (each rank passes its own values for the same keys)."""
    if not info.distributed:
        return dict(values)
    summed = all_reduce_sum(values, info=info)
    return {k: v / info.world_size for k, v in summed.items()}


def all_gather_objects(value: Any, *, info: DistInfo) -> list[Any]:
    """Every rank's ``value`` (picklable), indexed by rank."""
    if not info.distributed:
        return [value]
    gathered: list[Any] = [None] * info.world_size
    dist.all_gather_object(gathered, value)
    return gathered
