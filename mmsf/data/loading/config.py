"""``LoaderConfig``: how the loader reads, cuts, augments and batches clips (see ``loader``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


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
