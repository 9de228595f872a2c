"""WebDataset loader of stereo clips: shards -> decoded, augmented ``ClipBatch``es.

Pipeline per worker: seeded shard order (same on every rank) -> split by node (rank) -> split by
worker -> tar samples (``mmsf.data.shards.reader``: for local tars only the members a window needs are
read; other urls are streamed by webdataset) -> sample shuffle buffer -> decode with cv2 (16-bit GT
intact) and cut windows -> augmentation composed per clip (``mmsf.data.loading.augment``) and rendered with
OpenCV on uint8 straight into the batch (float32, or uint8 + tables with ``output="uint8"``; in
recycled shared memory when in a worker, see ``BufferPool``) -> batches. With
``resampled=True`` each (rank, worker) draws shards with replacement instead and ``epoch_samples``
ends the epoch. All randomness comes from one generator per (seed, rank, worker, epoch).

Windows. A raw sample stores a run of frames and owns the windows listed in meta.json
``window_starts`` (see ``mmsf.data.shards.index``). ``windows="random"`` picks one owned window per sample
per epoch (the released sampler's random phase), ``"first"`` the first, ``"all"`` every owned one;
``"auto"`` = random when augmenting, first otherwise. A ``frames`` shorter than the stored clip length
takes the window that *ends* where the owned one ends (KITTI 2015: frames .. 10, 11).

Corrupt samples (undecodable image, missing field, bad JSON, truncated tar) are skipped, counted and
reported at the end of the epoch (a log line and ``loader.stats``); ``strict=True`` raises instead,
naming the shard and the key.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import logging
import os
import random
import signal
import sys
from dataclasses import dataclass, field

import numpy as np
import torch
import webdataset as wds

from mmsf.data.loading import augment
from mmsf.data.loading.augment import RenderedClip, StereoClip
from mmsf.data.loading.batch import ClipBatch, collate
from mmsf.data.loading.buffers import BufferPool, SlotTracker, empty_frames
from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.decode import SampleError, decode_sample
from mmsf.data.shards import reader

log = logging.getLogger(__name__)


class LoaderError(ValueError):
    """The loader cannot go on: a corrupt sample or tar in strict mode, or too many of them otherwise.
    The message names the shard (and the sample) and the problem."""


SKIP_REPORT = 1  # a worker hands out its skip records once it has this many (see ClipDataset)
BAD_CHECK_MIN = 100  # samples read in an epoch before the share of corrupt ones is judged mid-epoch


@dataclass
class WorkerMessage:
    """What a worker's ``ClipDataset`` hands the consumer (``ClipLoader``): a batch or only skip records.

    ``good``: samples decoded since the last message; ``slot``: the ``BufferPool`` slot the batch lives
    in (-1: an untracked buffer); ``reused``: the worker's recycled-buffer count so far; ``fatal``: a
    strict-mode error, handed over rather than raised (see ``ClipDataset.__iter__``).
    """

    batch: ClipBatch | None = None
    skipped: list[dict] = field(default_factory=list)
    good: int = 0
    worker: int = 0
    slot: int = -1
    reused: int = 0
    fatal: str | None = None


def shuffle_buffer(samples, *, bufsize: int, initial: int, rng: random.Random):
    """Samples in a buffered random order: ``webdataset.filters.shuffle``'s algorithm (its 1.0 ``_shuffle``,
    owned here as it is private), so that the order for a seed is the one webdataset gives."""
    initial = min(initial, bufsize)
    buf = []
    for sample in samples:
        buf.append(sample)
        if len(buf) < bufsize:
            with contextlib.suppress(StopIteration):
                buf.append(next(samples))
        if len(buf) >= initial:
            yield _pick(buf, rng)
    while buf:
        yield _pick(buf, rng)


def _pick(buf: list, rng: random.Random):
    """Remove and return a random item of ``buf`` (the last item fills its place)."""
    k = rng.randint(0, len(buf) - 1)
    sample = buf[k]
    buf[k] = buf[-1]
    buf.pop()
    return sample


def process_clip(clip: StereoClip, cfg: LoaderConfig, gen: torch.Generator, *,
                 left: torch.Tensor | None = None, right: torch.Tensor | None = None) -> RenderedClip:
    """uint8 StereoClip -> float32 (T, 3, height, width) RGB in [0, 1]: crop, flip, scale-crop-resize,
    photometric (all composed, then rendered in one pass into ``left`` / ``right`` if given)."""
    exact, out_hw = cfg.exact_intrinsics, (cfg.height, cfg.width)
    if cfg.crop_hw is not None:
        clip = (augment.random_crop(clip, crop_hw=cfg.crop_hw, gen=gen) if cfg.augment
                else augment.center_crop(clip, crop_hw=cfg.crop_hw))
    if cfg.augment and clip.gt is None and float(torch.rand(1, generator=gen)) < cfg.flip_p:
        clip = augment.flip(clip, exact=exact)
    if not cfg.augment:
        clip = augment.resize(clip, out_hw=out_hw, exact=exact)
    else:
        clip = augment.random_scale_crop_resize(clip, out_hw=out_hw, scale_range=cfg.scale_range,
                                                max_translation=cfg.max_translation, gen=gen, exact=exact)
        if float(torch.rand(1, generator=gen)) < cfg.photometric_p:
            clip = augment.random_photometric(clip, gen=gen)
    dtype = torch.uint8 if cfg.output == "uint8" else torch.float32
    return augment.render(clip, left=left, right=right, dtype=dtype)


def init_worker(worker_id: int, parent_pid: int | None = None) -> None:
    """One torch thread per DataLoader worker: the workers already occupy the cores; and the worker dies
    with its parent.

    Not ``cv2.setNumThreads(1)``: in a forked worker whose parent already ran OpenCV's thread pool it
    deadlocks (it waits for the parent's pool threads, which do not exist in the child).
    Parent death: the DataLoader's own watchdog only runs between two items, so a worker busy inside
    one item outlived a killed trainer; on Linux the kernel now sends it SIGKILL (PR_SET_PDEATHSIG).
    """
    torch.set_num_threads(1)
    die_with_parent(parent_pid)


def die_with_parent(parent_pid: int | None) -> None:
    """Linux: have the kernel SIGKILL this process when its parent exits (no-op elsewhere).

    The kernel acts when the parent *thread* that started the process exits: DataLoader workers are
    started by the thread that iterates the loader, so iterate it from a thread that outlives it.
    """
    if not sys.platform.startswith("linux"):
        return
    pr_set_pdeathsig = 1
    try:
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):  # no prctl in this libc: the DataLoader's watchdog remains
        return
    if parent_pid is not None and os.getppid() != parent_pid:  # the parent died before prctl
        os._exit(1)


def resolve_rank(cfg: LoaderConfig) -> tuple[int, int]:
    """(rank, world size): the config, else torch.distributed, else env RANK / WORLD_SIZE, else (0, 1)."""
    if cfg.rank is not None or cfg.world_size is not None:
        rank, world = cfg.rank or 0, cfg.world_size or 1
    elif torch.distributed.is_available() and torch.distributed.is_initialized():
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
    else:
        rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    if not 0 <= rank < world:
        raise ValueError(f"rank {rank} outside world size {world}")
    return rank, world


def worker_seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(1)[0])


def split_by_node(urls: list[str], *, rank: int, world_size: int) -> list[str]:
    """This rank's shards (``webdataset.split_by_node`` semantics, with an explicit rank)."""
    return urls[rank::world_size]


def split_by_worker(urls: list[str], *, worker: int, num_workers: int) -> list[str]:
    return urls[worker::num_workers]


def no_samples_message(urls: list[str]) -> str:
    """The error of a shard set that yields no sample at all, naming (some of) its shards."""
    shown = ", ".join(urls[:5]) + (f" and {len(urls) - 5} more" if len(urls) > 5 else "")
    return (f"no sample in {len(urls)} shard(s): {shown} (each tar is empty, unreadable or holds no "
            "member named key.ext, e.g. 000001.l0.png)")


class ClipDataset(torch.utils.data.IterableDataset):
    """The per-worker pipeline; yields ``WorkerMessage``s.

    ``epoch`` is set by ``ClipLoader`` before each pass (workers get a fresh copy per epoch).
    """

    def __init__(self, urls: list[str], cfg: LoaderConfig, *, rank: int, world_size: int):
        super().__init__()
        self.urls, self.cfg, self.rank, self.world_size = list(urls), cfg, rank, world_size
        self.epoch = 0
        self.slot_flags: torch.Tensor | None = None  # (workers, SLOTS_PER_WORKER), set by ClipLoader

    def _shards(self, worker: int, num_workers: int, rng: random.Random):
        cfg = self.cfg
        if cfg.resampled:  # with replacement, independently per (rank, worker): no splitting needed
            while True:
                yield rng.choice(self.urls)
        urls = list(self.urls)
        if cfg.shardshuffle:  # the same permutation on every rank, so split_by_node partitions it
            random.Random(worker_seed(cfg.seed, self.epoch, 0x5EED)).shuffle(urls)
        urls = split_by_node(urls, rank=self.rank, world_size=self.world_size)
        yield from split_by_worker(urls, worker=worker, num_workers=num_workers)

    def __iter__(self):
        """The pipeline; a strict-mode error is handed to the consumer as an item (``{"fatal": message}``)
        rather than raised, so that the user sees the file and the problem instead of the worker's traceback
        wrapped by the DataLoader."""
        try:
            yield from self._pipeline()
        except LoaderError as exc:
            yield WorkerMessage(fatal=str(exc))

    def _pipeline(self):
        cfg = self.cfg
        info = torch.utils.data.get_worker_info()
        worker, num_workers = (0, 1) if info is None else (info.id, info.num_workers)
        seed = worker_seed(cfg.seed, self.rank, worker, self.epoch)
        rng, gen = random.Random(seed), torch.Generator().manual_seed(seed)
        skipped: list[dict] = []

        def on_tar_error(exn: Exception, url: str) -> None:
            if cfg.strict:
                raise LoaderError(f"{url}: unreadable shard ({exn})") from exn
            skipped.append({"url": url, "key": None, "reason": f"unreadable shard: {exn!r}"})

        # Shards opened since the last sample: once it holds every shard of a resampled (endless) draw,
        # no shard can yield a sample (empty tars, or members without ``key.ext`` names) and the draw would
        # spin forever without handing anything out.
        drawn: set[str] = set()

        def shards():
            for url in self._shards(worker, num_workers, rng):
                if cfg.resampled and len(drawn) == len(set(self.urls)):
                    raise LoaderError(no_samples_message(sorted(drawn)))
                drawn.add(url)
                yield url

        def counted(raw):
            # A sample read from a tar clears the record here, before any shuffle buffer holds it back; so
            # does an unreadable tar's mark (None): those count towards ``max_bad_fraction``, which ends
            # the draw with its own error.
            for sample in raw:
                drawn.clear()
                yield sample

        samples = counted(reader.iter_samples(shards(), on_error=on_tar_error, mark_errors=True))
        if cfg.shuffle_buffer > 1:
            samples = shuffle_buffer(samples, bufsize=cfg.shuffle_buffer,
                                     initial=max(1, cfg.shuffle_buffer // 2), rng=rng)
        batch_shape = (cfg.batch_size, cfg.frames, 3, cfg.height, cfg.width)
        dtype = torch.uint8 if cfg.output == "uint8" else torch.float32
        pool = BufferPool(None if self.slot_flags is None else self.slot_flags[worker], batch_shape, dtype)
        pending: list[tuple[RenderedClip, str, tuple[int, ...]]] = []
        slot, left, right = -1, None, None
        good = 0  # samples decoded since the last item handed out
        for sample in samples:
            decoded = []
            if sample is not None:  # None: iter_samples' mark after an unreadable tar
                key, url = sample.get("__key__", "?"), sample.get("__url__", "?")
                try:
                    decoded = decode_sample(sample, cfg, rng)
                    good += 1
                except (SampleError, reader.MemberError) as exc:
                    if cfg.strict:
                        raise LoaderError(f"{url}: sample {key}: {exc}") from None
                    skipped.append({"url": url, "key": key, "reason": str(exc)})
            if len(skipped) >= SKIP_REPORT:
                # handed out at once, so that the consumer can stop an epoch of unreadable samples (a
                # resampled one would never end) and the records do not pile up in the worker
                yield WorkerMessage(skipped=skipped, good=good, worker=worker, reused=pool.reused)
                skipped, good = [], 0
            for clip, frames in decoded:
                if not pending:  # buffers no consumer holds any more (see BufferPool)
                    slot, left, right = pool.acquire()
                i = len(pending)
                pending.append((process_clip(clip, cfg, gen, left=left[i], right=right[i]), key, frames))
                if len(pending) == cfg.batch_size:
                    yield WorkerMessage(batch=collate(pending, left=left, right=right), skipped=skipped,
                                        good=good, worker=worker, slot=slot, reused=pool.reused)
                    pending, skipped, good = [], [], 0
        if pending or skipped:
            n = len(pending)  # a last, partial batch: copied into buffers of its own size (once an epoch)
            batch = None
            if pending:
                part = [empty_frames((n, *batch_shape[1:]), dtype) for _ in range(2)]
                part[0].copy_(left[:n])
                part[1].copy_(right[:n])
                batch = collate(pending, left=part[0], right=part[1])
                if slot >= 0:
                    self.slot_flags[worker, slot] = 0  # never handed out
            yield WorkerMessage(batch=batch, skipped=skipped, good=good, worker=worker, reused=pool.reused)


class ClipLoader:
    """Iterable of ``ClipBatch``; one pass = one epoch. ``stats`` describes the last (or running) epoch."""

    def __init__(self, urls: list[str], cfg: LoaderConfig):
        if not urls:
            raise ValueError("no shard urls given to the loader")
        self.cfg = cfg
        self.rank, self.world_size = resolve_rank(cfg)
        if not cfg.resampled and len(urls) < self.world_size:
            raise ValueError(f"{len(urls)} shards for {self.world_size} ranks: a rank without shards would "
                             f"hang DDP; write more shards (mmsf shard --shards) or use resampled=True")
        self.dataset = ClipDataset(urls, cfg, rank=self.rank, world_size=self.world_size)
        self.epoch = 0
        self.stats: dict = {}

    def __iter__(self):
        cfg = self.cfg
        self.dataset.epoch = self.epoch
        tracker = SlotTracker(cfg.num_workers)
        self.dataset.slot_flags = tracker.flags
        self.stats = {"epoch": self.epoch, "clips": 0, "batches": 0, "skipped": 0, "skipped_keys": [],
                      "errors": [], "recycled_batches": 0, "good_samples": 0}
        reused: dict[int, int] = {}
        limit = None if cfg.epoch_samples is None else -(-cfg.epoch_samples // cfg.batch_size)
        loader = wds.WebLoader(self.dataset, batch_size=None, num_workers=cfg.num_workers,
                               prefetch_factor=2 if cfg.num_workers else None, persistent_workers=False,
                               worker_init_fn=(functools.partial(init_worker, parent_pid=os.getpid())
                                               if cfg.num_workers else None))
        try:
            for item in loader:
                if item.fatal is not None:
                    raise LoaderError(item.fatal)
                tracker.sweep()
                self.stats["good_samples"] += item.good
                reused[item.worker] = item.reused
                self.stats["recycled_batches"] = sum(reused.values())
                for record in item.skipped:
                    self.stats["skipped"] += 1
                    self.stats["errors"].append(record)
                    if record["key"] is not None:
                        self.stats["skipped_keys"].append(record["key"])
                if item.batch is None:
                    self._check_bad(final=False)
                    continue
                self.stats["batches"] += 1
                self.stats["clips"] += len(item.batch.keys)
                batch = item.batch
                tracker.hold(item.worker, item.slot, batch)
                del item
                yield batch
                del batch
                if limit is not None and self.stats["batches"] >= limit:
                    break
            self._check_bad(final=True)
        finally:
            self._report()
            self.epoch += 1

    def _check_bad(self, *, final: bool) -> None:
        """Raise ``LoaderError`` when too many of this epoch's samples were corrupt (``max_bad_fraction``)."""
        s, fraction = self.stats, self.cfg.max_bad_fraction
        bad, seen = s["skipped"], s["skipped"] + s["good_samples"]
        if not bad or (not final and seen < BAD_CHECK_MIN):
            return
        if s["good_samples"] == 0 or bad > fraction * seen:
            examples = "; ".join(f"{e['url']}:{e['key']}: {e['reason']}" for e in s["errors"][:3])
            raise LoaderError(f"loader epoch {s['epoch']} (rank {self.rank}): {bad} of {seen} samples read "
                              f"were corrupt or unreadable (more than max_bad_fraction {fraction:g}"
                              f"{'; none was readable' if not s['good_samples'] else ''}), e.g. {examples}")

    def _report(self) -> None:
        s = self.stats
        if s["skipped"]:
            log.warning("loader epoch %d (rank %d): %d clips in %d batches; %d corrupt samples skipped: %s",
                        s["epoch"], self.rank, s["clips"], s["batches"], s["skipped"],
                        "; ".join(f"{e['url']}:{e['key']}: {e['reason']}" for e in s["errors"][:10]))
        else:
            log.info("loader epoch %d (rank %d): %d clips in %d batches", s["epoch"], self.rank, s["clips"],
                     s["batches"])


def make_loader(urls: list[str], cfg: LoaderConfig) -> ClipLoader:
    """The loader of ``urls`` (tar paths, e.g. ``mmsf.data.shards.index.shard_urls(dir)``) under ``cfg``."""
    return ClipLoader(list(urls), cfg)
