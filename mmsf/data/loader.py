"""WebDataset loader of stereo clips: shards -> decoded, augmented ``ClipBatch``es.

Pipeline per worker: seeded shard order (same on every rank) -> split by node (rank) -> split by
worker -> tar samples (``mmsf.data.shard_reader``: for local tars only the members a window needs are
read; other urls are streamed by webdataset) -> sample shuffle buffer -> decode with cv2 (16-bit GT
intact) and cut windows -> augmentation composed per clip (``mmsf.data.augment``) and rendered with
OpenCV on uint8 straight into the batch (float32, or uint8 + tables with ``output="uint8"``; in
recycled shared memory when in a worker, see ``BufferPool``) -> batches. With
``resampled=True`` each (rank, worker) draws shards with replacement instead and ``epoch_samples``
ends the epoch. All randomness comes from one generator per (seed, rank, worker, epoch).

Windows. A raw sample stores a run of frames and owns the windows listed in meta.json
``window_starts`` (see ``mmsf.data.shards``). ``windows="random"`` picks one owned window per sample
per epoch (the released sampler's random phase), ``"first"`` the first, ``"all"`` every owned one;
``"auto"`` = random when augmenting, first otherwise. A ``frames`` shorter than the stored clip length
takes the window that *ends* where the owned one ends (KITTI 2015: frames .. 10, 11).

Corrupt samples (undecodable image, missing field, bad JSON, truncated tar) are skipped, counted and
reported at the end of the epoch (a log line and ``loader.stats``); ``strict=True`` raises instead,
naming the shard and the key.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import random
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from mmsf.data import augment, shard_reader
from mmsf.data.augment import Clip, RenderedClip

log = logging.getLogger(__name__)

GT_DISP = ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1")
GT_FLOW = ("flow_occ", "flow_noc")


@dataclass(frozen=True, kw_only=True)
class LoaderConfig:
    """How clips are read, cut, augmented and batched. ``height, width``: network resolution."""

    height: int
    width: int
    frames: int = 5  # window length T
    crop_hw: tuple[int, int] | None = None  # dataset-level crop (KITTI: 370 x 1224); random if augment
    augment: bool = False  # flip + scale-crop-resize + photometric; else resize only
    photometric_p: float = 0.5
    scale_range: tuple[float, float] = (0.93, 1.0)
    max_translation: float = 0.07
    flip_p: float = 0.5  # never applied to samples with GT (as released)
    shuffle_buffer: int = 0  # samples; 0 or 1 = no sample shuffle
    batch_size: int = 1
    num_workers: int = 0
    resampled: bool = False  # draw shards with replacement (infinite; use epoch_samples)
    epoch_samples: int | None = None  # clips per epoch on this rank (rounded up to whole batches)
    strict: bool = False  # raise on a corrupt sample instead of skipping it
    # non-strict: the epoch fails once more than this share of the samples read were corrupt (judged at
    # the end of an epoch, and mid-epoch once BAD_CHECK_MIN samples were read); 1.0 = only when none of
    # them was readable (a resampled epoch would otherwise spin forever on unreadable tars)
    max_bad_fraction: float = 1.0
    seed: int = 0
    windows: Literal["auto", "random", "first", "all"] = "auto"
    shardshuffle: bool = True  # shuffle the shard order per epoch (same order on every rank)
    exact_intrinsics: bool = True  # False: the released conventions (cx' = W - cx, scale W'/w)
    output: Literal["float32", "uint8"] = "float32"  # uint8: normalise on the device (ClipBatch.normalised)
    rank: int | None = None  # None: torch.distributed, else env RANK, else 0
    world_size: int | None = None  # None: torch.distributed, else env WORLD_SIZE, else 1

    def __post_init__(self) -> None:
        if self.height < 2 or self.width < 2 or self.frames < 1 or self.batch_size < 1:
            raise ValueError("height, width >= 2 and frames, batch_size >= 1 required")
        if self.num_workers < 0 or self.shuffle_buffer < 0:
            raise ValueError("num_workers and shuffle_buffer must be >= 0")
        if not 0 < self.scale_range[0] <= self.scale_range[1] <= 1:
            raise ValueError(f"scale_range must satisfy 0 < lo <= hi <= 1, got {self.scale_range}")
        if self.output not in ("float32", "uint8"):
            raise ValueError(f"output must be float32 or uint8, got {self.output!r}")
        if self.epoch_samples is not None and self.epoch_samples < 1:
            raise ValueError(f"epoch_samples must be >= 1 or null, got {self.epoch_samples}")
        if not 0 < self.max_bad_fraction <= 1:
            raise ValueError(f"max_bad_fraction must lie in (0, 1], got {self.max_bad_fraction}")
        if self.crop_hw is not None and min(self.crop_hw) < 2:
            raise ValueError(f"crop_hw must be at least 2 x 2, got {self.crop_hw}")
        for name in ("photometric_p", "flip_p", "max_translation"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")


def _to(obj, device):
    tensors = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    moved = {k: v.to(device) for k, v in tensors.items() if isinstance(v, torch.Tensor)}
    return dataclasses.replace(obj, **moved)


@dataclass
class KittiGT:
    """KITTI 2015 GT cropped like the images but NOT resized: maps ``(B, C, Hg, Wg)`` in pixels."""

    disp_occ_0: torch.Tensor
    disp_occ_0_valid: torch.Tensor
    disp_occ_1: torch.Tensor
    disp_occ_1_valid: torch.Tensor
    disp_noc_0: torch.Tensor
    disp_noc_0_valid: torch.Tensor
    disp_noc_1: torch.Tensor
    disp_noc_1_valid: torch.Tensor
    flow_occ: torch.Tensor  # (B, 2, Hg, Wg) [u, v]
    flow_occ_valid: torch.Tensor
    flow_noc: torch.Tensor
    flow_noc_valid: torch.Tensor
    obj_map: torch.Tensor  # (B, 1, Hg, Wg) int64
    k: torch.Tensor  # (B, 3, 3) original K after the crop, valid at (Hg, Wg)

    def to(self, device) -> KittiGT:
        return _to(self, device)


@dataclass
class ClipBatch:
    """left/right ``(B, T, 3, H, W)`` float32 in [0, 1]; k_* ``(B, 3, 3)`` valid at (H, W); baseline (B,) m.

    With ``LoaderConfig.output="uint8"`` left/right hold uint8 RGB levels and ``tables`` ``(B, 3, 256)``
    the float value of each level per channel (photometric augmentation and /255 composed); call
    ``normalised()`` (after ``to(device)``) for the float32 frames.
    """

    left: torch.Tensor
    right: torch.Tensor
    k_left: torch.Tensor
    k_right: torch.Tensor
    baseline: torch.Tensor
    keys: list[str]
    gt: KittiGT | None = None
    frames: list[tuple[int, ...]] = field(default_factory=list)  # source frame indices per clip
    tables: torch.Tensor | None = None  # (B, 3, 256) float32 for uint8 frames, else None

    def to(self, device) -> ClipBatch:
        out = _to(self, device)
        return dataclasses.replace(out, gt=None if self.gt is None else self.gt.to(device))

    def normalised(self) -> ClipBatch:
        """The batch with float32 frames in [0, 1], computed where the frames are (a float batch as is).

        Exactly the values the float32 loader output has: both apply the same table to the same level.
        """
        if self.tables is None:
            return self
        b, t = self.left.shape[:2]
        offset = (torch.arange(b * 3, device=self.left.device) * 256).view(b, 1, 3, 1, 1)
        flat = self.tables.reshape(-1)

        def lookup(frames: torch.Tensor) -> torch.Tensor:
            return flat[frames.long() + offset]

        return dataclasses.replace(self, left=lookup(self.left), right=lookup(self.right), tables=None)


class SampleError(ValueError):
    """A corrupt or incomplete sample (skipped unless strict)."""


class LoaderError(ValueError):
    """The loader cannot go on: a corrupt sample or tar in strict mode, or too many of them otherwise.
    The message names the shard (and the sample) and the problem."""


SKIP_REPORT = 1  # a worker hands out its skip records once it has this many (see ClipDataset)
BAD_CHECK_MIN = 100  # samples read in an epoch before the share of corrupt ones is judged mid-epoch


def _json(sample: dict, name: str) -> dict:
    if name not in sample:
        raise SampleError(f"missing field {name}")
    data = sample[name]  # a shard_reader.MemberError (truncated, changed) passes as it is
    try:
        value = json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise SampleError(f"bad JSON in {name} ({exc})") from None
    if not isinstance(value, dict):
        raise SampleError(f"{name} is not a JSON object")
    return value


def _field(sample: dict, stem: str) -> tuple[str, bytes | memoryview]:
    """(field name, its bytes) of an image; a lazy local sample hands out a view, not a copy."""
    for ext in ("png", "jpg"):
        name = f"{stem}.{ext}"
        if name in sample:
            if isinstance(sample, shard_reader.LazySample):
                return name, sample.view(name)
            return name, sample[name]
    raise SampleError(f"missing field {stem}.png / {stem}.jpg")


def _decode_bgr(data: bytes, name: str) -> np.ndarray:
    """8-bit image bytes -> uint8 BGR (H, W, 3); a bad image is a SampleError (skipped unless strict)."""
    from mmsf.data.kitti_raw import decode_image_bgr

    try:
        return decode_image_bgr(data, name)
    except ValueError as exc:
        raise SampleError(str(exc)) from None


def window_starts(meta: dict, *, stored: int, frames: int, mode: str, rng: random.Random) -> list[int]:
    """Offsets into the stored run of the windows this sample yields (see the module docstring)."""
    clip_length = int(meta.get("clip_length", stored))
    owned = [int(s) for s in meta.get("window_starts", range(stored - clip_length + 1))]
    # KITTI 2015 shards with the diagnostic frames (meta ``long_window``) may be read as longer
    # windows that start where the owned one starts (frames 07..13; see mmsf.data.kitti2015_shards)
    long_window = int(meta.get("long_window", clip_length))
    if frames > max(clip_length, long_window):
        raise ValueError(f"the loader wants {frames}-frame windows but the shards hold {clip_length}-frame "
                         f"clips; re-shard with --clip-length {frames}")
    if frames > clip_length:
        starts = [s for s in owned if s + frames <= stored]
    else:
        starts = [s + clip_length - frames for s in owned if s + clip_length <= stored]
    if not starts:
        raise SampleError(f"no complete window in {stored} stored frames")
    if mode == "random":
        return [starts[rng.randrange(len(starts))]]
    return starts[:1] if mode == "first" else starts


def _decode_gt(sample: dict, key: str) -> dict[str, torch.Tensor]:
    from mmsf.data import kitti2015

    gt: dict[str, torch.Tensor] = {}
    for name in (*GT_DISP, *GT_FLOW, "obj_map"):
        if f"{name}.png" not in sample:
            raise SampleError(f"missing field {name}.png")
        data, where = sample[f"{name}.png"], f"{key}.{name}.png"
        if name in GT_DISP:
            disp, valid = kitti2015.decode_disp_png(data, where)
            gt[name], gt[f"{name}_valid"] = torch.from_numpy(disp)[None], torch.from_numpy(valid)[None]
        elif name in GT_FLOW:
            flow, valid = kitti2015.decode_flow_png(data, where)
            gt[name] = torch.from_numpy(np.ascontiguousarray(flow.transpose(2, 0, 1)))
            gt[f"{name}_valid"] = torch.from_numpy(valid)[None]
        else:
            gt[name] = torch.from_numpy(kitti2015.decode_obj_map(data, where).astype(np.int64))[None]
    shapes = {tuple(v.shape[-2:]) for v in gt.values()}
    if len(shapes) != 1:
        raise SampleError(f"GT maps differ in size: {sorted(shapes)}")
    return gt


def decode_sample(sample: dict, cfg: LoaderConfig, rng: random.Random) -> list[tuple[Clip, tuple[int, ...]]]:
    """Raw tar sample -> [(uint8 Clip of one window, source frame indices)]; raises ``SampleError``."""
    key = sample.get("__key__", "?")
    meta, calib = _json(sample, "meta.json"), _json(sample, "calib.json")
    stored = sum(1 for k in sample if k.startswith("l") and k[1:].split(".")[0].isdigit())
    frame_ids = list(meta.get("frames", range(stored)))
    if stored == 0 or len(frame_ids) != stored:
        raise SampleError(f"{stored} stored left frames but meta.json lists {len(frame_ids)}")
    try:
        k_left = np.asarray(calib["k_left"], dtype=np.float64)
        k_right = np.asarray(calib["k_right"], dtype=np.float64)
        baseline = float(calib["baseline"])
        size = tuple(int(v) for v in calib["image_size"])
    except (KeyError, TypeError, ValueError) as exc:
        raise SampleError(f"bad calib.json ({exc!r})") from None
    if k_left.shape != (3, 3) or k_right.shape != (3, 3):
        raise SampleError("calib.json intrinsics are not 3x3")
    mode = cfg.windows if cfg.windows != "auto" else ("random" if cfg.augment else "first")
    starts = window_starts(meta, stored=stored, frames=cfg.frames, mode=mode, rng=rng)
    needed = sorted({s + t for s in starts for t in range(cfg.frames)})
    images: dict[tuple[str, int], np.ndarray] = {}
    for view in ("l", "r"):
        for t in needed:
            name, data = _field(sample, f"{view}{t}")
            img = _decode_bgr(data, name)
            if (img.shape[1], img.shape[0]) != size:
                raise SampleError(f"{name} is {img.shape[1]}x{img.shape[0]}, calib.json says "
                                  f"{size[0]}x{size[1]}")
            images[view, t] = img
    gt = _decode_gt(sample, key) if "disp_occ_0.png" in sample else None
    if gt is not None and tuple(next(iter(gt.values())).shape[-2:]) != (size[1], size[0]):
        raise SampleError(f"GT size differs from the image size {size[0]}x{size[1]}")
    clips = []
    for s in starts:
        # the decoded BGR arrays themselves (no copy): ``augment.render`` reads them once
        left, right = ([images[v, s + t] for t in range(cfg.frames)] for v in ("l", "r"))
        k_gt = None if gt is None else k_left.copy()
        clips.append((Clip(left, right, k_left.copy(), k_right.copy(), baseline, gt, k_gt),
                      tuple(int(frame_ids[s + t]) for t in range(cfg.frames))))
    return clips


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
        from torch.multiprocessing.reductions import StorageWeakRef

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


def process_clip(clip: Clip, cfg: LoaderConfig, gen: torch.Generator, *,
                 left: torch.Tensor | None = None, right: torch.Tensor | None = None) -> RenderedClip:
    """uint8 Clip -> float32 (T, 3, height, width) RGB in [0, 1]: crop, flip, scale-crop-resize,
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


def collate(items: list[tuple[RenderedClip, str, tuple[int, ...]]], *,
            left: torch.Tensor | None = None, right: torch.Tensor | None = None) -> ClipBatch:
    """Stack rendered clips (or take ``left``/``right`` ``(B, T, 3, H, W)`` they were rendered into);
    GT maps must share one size (crop them, or use batch_size 1)."""
    clips = [c for c, _, _ in items]
    with_gt = {c.gt is not None for c in clips}
    if len(with_gt) != 1:
        raise ValueError("a batch mixes samples with and without KITTI 2015 GT; use separate loaders")
    gt = None
    if clips[0].gt is not None:
        shapes = {tuple(c.gt["disp_occ_0"].shape) for c in clips}
        if len(shapes) != 1:
            raise ValueError(f"GT sizes differ within a batch {sorted(shapes)}: set crop_hw or batch_size 1")
        gt = KittiGT(**{name: torch.stack([c.gt[name] for c in clips]) for name in clips[0].gt},
                     k=torch.stack([c.k_gt for c in clips]).float())
    if left is None or right is None:
        left, right = torch.stack([c.left for c in clips]), torch.stack([c.right for c in clips])
    return ClipBatch(
        left=left, right=right,
        k_left=torch.stack([c.k_left for c in clips]).float(),
        k_right=torch.stack([c.k_right for c in clips]).float(),
        baseline=torch.tensor([c.baseline for c in clips], dtype=torch.float32),
        keys=[k for _, k, _ in items], gt=gt, frames=[f for _, _, f in items],
        tables=None if clips[0].tables is None else torch.stack([c.tables for c in clips]))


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
    import sys

    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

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


class ClipDataset(torch.utils.data.IterableDataset):
    """The per-worker pipeline; yields ``{"batch": ClipBatch | None, "skipped": [records]}``.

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
            yield {"fatal": str(exc)}

    def _pipeline(self):
        import webdataset as wds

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

        samples = shard_reader.iter_samples(self._shards(worker, num_workers, rng), on_error=on_tar_error,
                                            mark_errors=True)
        if cfg.shuffle_buffer > 1:
            samples = wds.filters._shuffle(samples, bufsize=cfg.shuffle_buffer,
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
                except (SampleError, shard_reader.MemberError) as exc:
                    if cfg.strict:
                        raise LoaderError(f"{url}: sample {key}: {exc}") from None
                    skipped.append({"url": url, "key": key, "reason": str(exc)})
            if len(skipped) >= SKIP_REPORT:
                # handed out at once, so that the consumer can stop an epoch of unreadable samples (a
                # resampled one would never end) and the records do not pile up in the worker
                yield {"batch": None, "skipped": skipped, "good": good, "worker": worker, "slot": -1,
                       "reused": pool.reused}
                skipped, good = [], 0
            for clip, frames in decoded:
                if not pending:  # buffers no consumer holds any more (see BufferPool)
                    slot, left, right = pool.acquire()
                i = len(pending)
                pending.append((process_clip(clip, cfg, gen, left=left[i], right=right[i]), key, frames))
                if len(pending) == cfg.batch_size:
                    yield {"batch": collate(pending, left=left, right=right), "skipped": skipped,
                           "good": good, "worker": worker, "slot": slot, "reused": pool.reused}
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
            yield {"batch": batch, "skipped": skipped, "good": good, "worker": worker, "slot": -1,
                   "reused": pool.reused}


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
        import webdataset as wds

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
                if "fatal" in item:
                    raise LoaderError(item["fatal"])
                tracker.sweep()
                self.stats["good_samples"] += item["good"]
                reused[item["worker"]] = item["reused"]
                self.stats["recycled_batches"] = sum(reused.values())
                for record in item["skipped"]:
                    self.stats["skipped"] += 1
                    self.stats["errors"].append(record)
                    if record["key"] is not None:
                        self.stats["skipped_keys"].append(record["key"])
                if item["batch"] is None:
                    self._check_bad(final=False)
                    continue
                self.stats["batches"] += 1
                self.stats["clips"] += len(item["batch"].keys)
                batch = item["batch"]
                tracker.hold(item["worker"], item["slot"], batch)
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
    """The loader of ``urls`` (tar paths, e.g. ``mmsf.data.shards.shard_urls(dir)``) under ``cfg``."""
    return ClipLoader(list(urls), cfg)
