"""Endless, resumable streams of training clips over data epochs.

A ``DataStream`` rebuilds the WebDataset loader at every data epoch with a seed derived from
(loader seed, epoch), so the clip order of epoch ``e`` is a pure function of the config and ``e``.
Its position is ``(epoch, consumed)``; it is saved in ``latest.ckpt`` and on resume the epoch's loader
is rebuilt and ``consumed`` clips are drawn and dropped. That makes a resumed run see exactly the
clips an uninterrupted run would (bit-identical weights on CPU when the loader is deterministic for
a fixed seed), at the cost of re-decoding at most one data epoch of clips on resume.
(Plain webdataset has no cheaper mid-epoch seek; see ecosystem facts 6.)
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator

from tqdm import tqdm

from mmsf.data.loader import ClipBatch, LoaderConfig, make_loader

log = logging.getLogger(__name__)

_EPOCH_SEED_STRIDE = 1_000_003  # a prime, so (seed, epoch) pairs of nearby seeds do not collide


class DataStream:
    """``next(stream)`` -> ClipBatch, forever; ``state_dict()`` / ``load_state_dict()`` for resume."""

    def __init__(self, *, name: str, urls: list[str], config: LoaderConfig, show_progress: bool = True):
        if not urls:
            raise ValueError(f"{name}: no shard urls")
        self.name = name
        self.urls = list(urls)
        self.config = config
        self.show_progress = show_progress
        self.epoch = 0
        self.consumed = 0  # clips drawn from the current epoch
        self._iterator: Iterator[ClipBatch] | None = None

    def epoch_config(self, epoch: int) -> LoaderConfig:
        return dataclasses.replace(self.config, seed=self.config.seed + _EPOCH_SEED_STRIDE * epoch)

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "consumed": self.consumed}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch, self.consumed = int(state["epoch"]), int(state["consumed"])
        self._iterator = None

    def _open(self) -> Iterator[ClipBatch]:
        iterator = iter(make_loader(self.urls, self.epoch_config(self.epoch)))
        if self.consumed:
            log.info("%s: fast-forwarding %d clips into data epoch %d", self.name, self.consumed, self.epoch)
            skip = range(self.consumed)
            if self.show_progress:
                skip = tqdm(skip, desc=f"{self.name}: resume data position", leave=False)
            for _ in skip:
                if next(iterator, None) is None:
                    raise RuntimeError(
                        f"{self.name}: data epoch {self.epoch} ended before the saved position "
                        f"{self.consumed}: the shards changed since the checkpoint was written"
                    )
        return iterator

    def __iter__(self) -> DataStream:
        return self

    def __next__(self) -> ClipBatch:
        if self._iterator is None:
            self._iterator = self._open()
        batch = next(self._iterator, None)
        if batch is None:
            if self.consumed == 0:
                raise RuntimeError(f"{self.name}: the loader yielded no clips (shards: {self.urls[0]} ...)")
            self.epoch, self.consumed = self.epoch + 1, 0
            self._iterator = self._open()
            batch = next(self._iterator, None)
            if batch is None:
                raise RuntimeError(f"{self.name}: data epoch {self.epoch} yielded no clips")
        self.consumed += 1
        return batch
