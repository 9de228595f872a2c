"""Endless, resumable streams of training clips over data epochs.

A ``DataStream`` iterates the loader epoch after epoch. The loader draws all its randomness from
generators seeded by (seed, rank, worker, epoch), so the clips of epoch ``e`` are a pure function of the
config and ``e``. The stream's position is ``(epoch, consumed)``; it is saved in ``latest.ckpt``, and on
resume the loader is set to that epoch and ``consumed`` clips are drawn and dropped. A resumed run thus
sees exactly the clips an uninterrupted run would (bit-identical weights on CPU), at the cost of
re-decoding at most one data epoch on resume: plain webdataset has no cheaper mid-epoch seek.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

from tqdm import tqdm

from mmsf.data.loading.batch import ClipBatch
from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import make_loader, no_samples_message

log = logging.getLogger(__name__)


class DataStream:
    """``next(stream)`` -> ClipBatch, forever; ``state_dict()`` / ``load_state_dict()`` for resume."""

    def __init__(self, *, name: str, urls: list[str], config: LoaderConfig, show_progress: bool = True):
        self.name = name
        self.urls = list(urls)
        self.loader = make_loader(urls, config)
        self.show_progress = show_progress
        self.epoch = 0
        self.consumed = 0  # batches drawn from the current epoch
        self._iterator: Iterator[ClipBatch] | None = None

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "consumed": self.consumed}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch, self.consumed = int(state["epoch"]), int(state["consumed"])
        self._iterator = None

    def _open(self) -> Iterator[ClipBatch]:
        self.loader.epoch = self.epoch
        iterator = iter(self.loader)
        if self.consumed:
            log.info(
                "%s: fast-forwarding %d batches into data epoch %d", self.name, self.consumed, self.epoch
            )
            for _ in tqdm(
                range(self.consumed),
                desc=f"{self.name}: restore data position",
                leave=False,
                disable=not self.show_progress,
            ):
                if next(iterator, None) is None:
                    raise RuntimeError(
                        f"{self.name}: data epoch {self.epoch} ended before the saved position "
                        f"{self.consumed}: the shards changed since the checkpoint was written"
                    )
        return iterator

    def _empty_epoch(self) -> str:
        return f"{self.name}: data epoch {self.epoch} yielded no clips: {no_samples_message(self.urls)}"

    def __iter__(self) -> DataStream:
        return self

    def __next__(self) -> ClipBatch:
        if self._iterator is None:
            self._iterator = self._open()
        batch = next(self._iterator, None)
        if batch is None:
            if self.consumed == 0:
                raise RuntimeError(self._empty_epoch())
            self.epoch, self.consumed = self.epoch + 1, 0
            self._iterator = self._open()
            batch = next(self._iterator, None)
            if batch is None:
                raise RuntimeError(self._empty_epoch())
        self.consumed += 1
        return batch
