"""The loader's output types: ``ClipBatch`` (frames, intrinsics, keys) and its KITTI 2015 ``KittiGT``,
and ``collate``, which stacks rendered clips into one."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch

from mmsf.data.loading.augment import RenderedClip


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
