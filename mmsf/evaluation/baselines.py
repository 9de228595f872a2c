"""Reference checkpoints every trained model must beat: the untrained network and a constant predictor.

* ``untrained``: the network of a preset with its (seeded) initial weights.
* ``constant``: the median valid disparity of a KITTI 2015-style shard set (as a fraction of each
  image's width) everywhere, and zero scene flow.

Both are written as ordinary mmsf checkpoints (with the input resolution in ``extra["config"]``),
so evaluate / export-kitti / infer run on them unchanged.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import webdataset as wds

from mmsf.data.formats.kitti2015 import decode_disp_png
from mmsf.data.shards.index import shard_urls
from mmsf.models import build_model, save_checkpoint


def median_disparity_fraction(shard_dir: str | Path, *, gt_name: str = "disp_occ_0") -> float:
    """Median of the valid ``gt_name`` disparities of a KITTI 2015-style shard set, over image width."""
    values = []
    for sample in wds.WebDataset(shard_urls(shard_dir), shardshuffle=False, empty_check=False):
        field = f"{gt_name}.png"
        if field not in sample:
            raise ValueError(
                f"{shard_dir}: sample {sample['__key__']} has no {field} (not a KITTI 2015 set?)")
        disp, valid = decode_disp_png(sample[field], f"{sample['__key__']}/{field}")
        values.append(disp[valid] / disp.shape[1])
    if not values or not sum(v.size for v in values):
        raise ValueError(f"{shard_dir}: no valid {gt_name} pixels to take a median of")
    return float(np.median(np.concatenate(values)))


def make_baseline(
    *, kind: str, out: str | Path, height: int, width: int, preset: str = "mmsf", seed: int = 0,
    kitti_shards: str | Path | None = None,
) -> dict:
    """Write the ``kind`` baseline checkpoint to ``out``; returns a description of it."""
    if kind == "untrained":
        torch.manual_seed(seed)
        model = build_model(preset)
        info = {"kind": kind, "preset": preset, "seed": seed}
    elif kind == "constant":
        if kitti_shards is None:
            raise ValueError("the constant baseline needs --kitti-shards (its median disparity)")
        fraction = median_disparity_fraction(kitti_shards)
        model = build_model("constant", disparity=fraction)
        info = {"kind": kind, "disparity_fraction": fraction, "source": str(kitti_shards)}
    else:
        raise ValueError(f"unknown baseline {kind!r}; choose untrained or constant")
    config = {"val_data": {"height": height, "width": width}, "baseline": info}
    save_checkpoint(out, model=model, extra={"config": config})
    return info
