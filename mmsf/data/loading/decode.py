"""Tar sample -> uint8 ``StereoClip``s: JSON records, images (cv2, 16-bit GT intact), the windows a
sample yields (see ``loader``'s docstring), and ``SampleError`` for a corrupt sample."""

from __future__ import annotations

import json
import random

import numpy as np
import torch

from mmsf.data.formats import kitti2015
from mmsf.data.formats.kitti_raw import decode_image_bgr
from mmsf.data.loading.augment import StereoClip
from mmsf.data.loading.config import LoaderConfig
from mmsf.data.shards import reader

GT_DISP = ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1")
GT_FLOW = ("flow_occ", "flow_noc")


class SampleError(ValueError):
    """A corrupt or incomplete sample (skipped unless strict)."""


def _json(sample: dict, name: str) -> dict:
    if name not in sample:
        raise SampleError(f"missing field {name}")
    data = sample[name]  # a reader.MemberError (truncated, changed) passes as it is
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
            if isinstance(sample, reader.LazySample):
                return name, sample.view(name)
            return name, sample[name]
    raise SampleError(f"missing field {stem}.png / {stem}.jpg")


def _decode_bgr(data: bytes, name: str) -> np.ndarray:
    """8-bit image bytes -> uint8 BGR (H, W, 3); a bad image is a SampleError (skipped unless strict)."""
    try:
        return decode_image_bgr(data, name)
    except ValueError as exc:
        raise SampleError(str(exc)) from None


def window_starts(meta: dict, *, stored: int, frames: int, mode: str, rng: random.Random) -> list[int]:
    """Offsets into the stored run of the windows this sample yields (see the module docstring)."""
    clip_length = int(meta.get("clip_length", stored))
    owned = [int(s) for s in meta.get("window_starts", range(stored - clip_length + 1))]
    # KITTI 2015 shards with the diagnostic frames (meta ``long_window``) may be read as longer
    # windows that start where the owned one starts (frames 07..13; see mmsf.data.shards.kitti2015)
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


def decode_sample(sample: dict, cfg: LoaderConfig,
                  rng: random.Random) -> list[tuple[StereoClip, tuple[int, ...]]]:
    """Raw tar sample -> [(uint8 StereoClip of one window, source frame indices)]; raises ``SampleError``."""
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
        clips.append((StereoClip(left, right, k_left.copy(), k_right.copy(), baseline, gt, k_gt),
                      tuple(int(frame_ids[s + t]) for t in range(cfg.frames))))
    return clips
