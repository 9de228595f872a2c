"""Batch buffers in shared memory, recycled per worker (``BufferPool``) and freed by the consumer
(``SlotTracker``) once the batch's tensors are gone."""

from __future__ import annotations

import numpy as np
import torch
from torch.multiprocessing.reductions import StorageWeakRef

from mmsf.data.loading.batch import ClipBatch


def empty_frames(shape: tuple[int, ...], dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Uninitialised tensor; inside a DataLoader worker it lives in shared memory, so the
    batch reaches the main process as a file descriptor instead of being copied (as torch's
    ``default_collate`` does in workers). Full-resolution clips are ~56 MB of float32."""
    if torch.utils.data.get_worker_info() is None:
        return torch.empty(shape, dtype=dtype)
    numel = int(np.prod(shape))
    storage = torch.UntypedStorage._new_shared(numel * dtype.itemsize)
    return torch.empty(0, dtype=dtype).set_(storage, 0, shape)


SLOTS_PER_WORKER = 6  # > prefetch_factor (2) + the batch being consumed + the one being filled


class BufferPool:
    """Recycled batch buffers of one worker, so each batch is written into memory that is already mapped.

    Writing a batch into fresh shared memory costs more than rendering it: every 4 KiB page is
    faulted in and zeroed by the kernel (~14 ms for one 28 MB full-resolution view, against ~2 ms to
    write the same bytes into mapped pages). ``flags[slot]`` lives in shared memory: the worker sets
    it to 1 when it hands a slot out, and the consumer (``ClipLoader``) sets it back to 0 once every
    tensor of that batch is gone on its side (``torch.multiprocessing`` storage weak references),
    so a buffer the user still holds, in a list or a view, is never written again. When every slot
    is busy a fresh, untracked buffer is used: the pool never blocks.
    """

    def __init__(self, flags: torch.Tensor | None, shape: tuple[int, ...], dtype=torch.float32):
        self.flags, self.shape, self.dtype, self.buffers = flags, shape, dtype, []
        self.reused = 0  # batches written into a recycled buffer

    def acquire(self) -> tuple[int, torch.Tensor, torch.Tensor]:
        """(slot or -1, left, right) buffers of ``shape``."""
        if self.flags is not None:
            for slot, pair in enumerate(self.buffers):
                if int(self.flags[slot]) == 0:
                    self.flags[slot] = 1
                    self.reused += 1
                    return slot, *pair
            if len(self.buffers) < len(self.flags):
                self.buffers.append(self._fresh())
                self.flags[len(self.buffers) - 1] = 1
                return len(self.buffers) - 1, *self.buffers[-1]
        return -1, *self._fresh()

    def _fresh(self) -> tuple[torch.Tensor, torch.Tensor]:
        return empty_frames(self.shape, self.dtype), empty_frames(self.shape, self.dtype)


class SlotTracker:
    """Consumer side of ``BufferPool``: frees a (worker, slot) once its batch's tensors are all dead.

    Only with worker processes: in-process, the pool's own references would keep every buffer alive
    (there, fresh buffers are used, as the page-fault cost is the same either way for malloc'd memory
    the allocator has returned to the kernel).
    """

    def __init__(self, num_workers: int):
        self.flags = None
        if num_workers:
            self.flags = torch.zeros((num_workers, SLOTS_PER_WORKER), dtype=torch.uint8).share_memory_()
        self.held: list[tuple[int, int, list]] = []

    def hold(self, worker: int, slot: int, batch: ClipBatch) -> None:
        if slot >= 0:
            refs = [StorageWeakRef(t.untyped_storage()) for t in (batch.left, batch.right)]
            self.held.append((worker, slot, refs))

    def sweep(self) -> None:
        still = []
        for worker, slot, refs in self.held:
            if all(ref.expired() for ref in refs):
                self.flags[worker, slot] = 0
            else:
                still.append((worker, slot, refs))
        self.held = still
