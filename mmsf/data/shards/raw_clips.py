"""KITTI raw (and synthetic) drives as clip shards (``mmsf shard``): plan the stored runs, read or
transcode the frames, write the set with ``index.write_shard_set``.

Storage scheme: with clip length L (5) and stride S = L - 1 (4), sample k stores the contiguous run
of frames kS .. kS + 2S - 1 (8 frames; fewer at the end of a drive) and owns the windows starting at
kS .. kS + S - 1 (offsets 0..S-1 into the run, listed in meta.json "window_starts"). Every L-frame
window of the drive is owned by exactly one sample, and every frame is stored at most twice. The
released sampler's 4 phase offsets become the loader's random choice among a sample's windows.
"""

from __future__ import annotations

import tempfile
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from mmsf.data.formats.kitti_raw import decode_image, parse_calib_cam_to_cam, read_drive
from mmsf.data.formats.splits import read_split
from mmsf.data.shards.index import (
    calib_record,
    is_png,
    json_bytes,
    png_size,
    prepare_out_dir,
    write_shard_set,
)
from mmsf.data.shards.tar_writer import map_frame, scratch_name
from mmsf.utils.io import file_sha256

KIND = "kitti_raw"  # index.json "kind": a set of one kind never replaces another


def clip_runs(num_frames: int, clip_length: int) -> list[tuple[int, int, tuple[int, ...]]]:
    """(first frame, end frame (exclusive), window starts as offsets) of each stored run of a drive."""
    if clip_length < 2:
        raise ValueError(f"clip length must be >= 2, got {clip_length}")
    stride = clip_length - 1
    runs = []
    for first in range(0, num_frames - clip_length + 1, stride):
        end = min(first + 2 * stride, num_frames)
        last_start = min(first + stride - 1, num_frames - clip_length)
        runs.append((first, end, tuple(range(last_start - first + 1))))
    return runs


class FrameSource:
    """Stored bytes of each frame: the original PNG (checked, never re-encoded) or a JPEG transcode.

    ``verify="crc"`` checks PNG structure and chunk CRCs (byte-copy speed); ``"decode"`` decodes every
    frame. Each file is checked once even though it is stored twice. Errors name the path.
    """

    def __init__(self, *, image_format: str, verify: str, jpeg_dir: Path | None = None):
        if image_format not in ("png", "jpg"):
            raise ValueError(f"image format must be 'png' or 'jpg', got {image_format!r}")
        if verify not in ("crc", "decode"):
            raise ValueError(f"verify must be 'crc' or 'decode', got {verify!r}")
        self.image_format, self.verify, self.jpeg_dir = image_format, verify, jpeg_dir
        self._checked: set[Path] = set()

    def _check(self, path: Path, data: bytes, image_size: tuple[int, int]) -> None:
        if self.verify == "decode" or not is_png(data):
            img = decode_image(data, str(path))
            size = (img.shape[1], img.shape[0])
        else:
            size = png_size(data, str(path))
        if tuple(size) != tuple(image_size):
            raise ValueError(f"{path}: image is {size[0]}x{size[1]}, calibration says "
                             f"{image_size[0]}x{image_size[1]}")

    def read(self, path: Path, image_size: tuple[int, int]) -> tuple[bytes | memoryview, str]:
        """(bytes to store (a read-only memory map, see ``map_frame``), extension) of one frame."""
        if self.image_format == "jpg" and path.suffix.lower() == ".png":
            return map_frame(self.jpeg_dir / jpeg_name(path)), "jpg"
        data = map_frame(path)
        ext = "jpg" if path.suffix.lower() in (".jpg", ".jpeg") else "png"
        if ext == "jpg" and self.image_format == "png":
            raise ValueError(f"{path}: source frame is a JPEG; use --image-format jpg to store JPEG frames")
        if path not in self._checked:
            self._check(path, data, image_size)
            self._checked.add(path)
        return data, ext


def jpeg_name(path: Path) -> str:
    """Unique flat name of the JPEG transcode of a frame (drive / camera / frame)."""
    return f"{path.parents[2].name}__{path.parents[1].name}__{path.stem}.jpg"


def transcode_jpeg(task: tuple[str, str, int, tuple[int, int]]) -> None:
    """Decode one PNG frame and write it as JPEG (cv2, 4:2:0 as ImageMagick's default)."""
    src, dst, quality, image_size = task
    try:
        data = Path(src).read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{src}: frame not found") from None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{src}: cannot decode image (truncated or not a PNG)")
    if (img.shape[1], img.shape[0]) != tuple(image_size):
        raise ValueError(f"{src}: image is {img.shape[1]}x{img.shape[0]}, calibration says "
                         f"{image_size[0]}x{image_size[1]}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    if hasattr(cv2, "IMWRITE_JPEG_SAMPLING_FACTOR"):
        params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420]
    ok, buf = cv2.imencode(".jpg", img, params)
    if not ok:
        raise RuntimeError(f"{src}: JPEG encoding failed")
    Path(dst).write_bytes(buf.tobytes())


def plan_raw_samples(*, split, subset: str, root: Path, clip_length: int) -> list[dict]:
    """One plan per stored run: key, drive, date, frames, window_starts, left/right paths."""
    plans = []
    for drive_name in split.drives(subset):
        drive = read_drive(root, drive_name)
        if len(drive.frames) != split.frames[drive_name]:
            raise ValueError(f"{drive.path}: {len(drive.frames)} frames on disk, the split manifest says "
                             f"{split.frames[drive_name]} (re-run `mmsf split`)")
        runs = clip_runs(len(drive.frames), clip_length)
        if not runs:
            raise ValueError(f"{drive.path}: {len(drive.frames)} frames, fewer than one "
                             f"{clip_length}-frame clip")
        for first, end, starts in runs:
            plans.append({"key": f"{drive_name}-{first:010d}", "drive": drive_name, "date": drive.date,
                          "frames": list(drive.frames[first:end]), "window_starts": list(starts),
                          "left": drive.left_paths[first:end], "right": drive.right_paths[first:end]})
    return plans


def write_raw_shards(
    *,
    split_path: Path,
    subset: str,
    root: Path,
    out_dir: Path,
    num_shards: int = 8,
    image_format: str = "png",
    jpeg_quality: int = 92,
    seed: int = 0,
    clip_length: int = 5,
    verify: str = "crc",
    workers: int = 1,
    progress: bool = True,
) -> dict:
    """Shard the ``subset`` drives of a split manifest (see the storage scheme above); return the index."""
    split = read_split(split_path)
    root, out_dir = Path(root), Path(out_dir)
    if not 1 <= jpeg_quality <= 100:
        raise ValueError(f"JPEG quality must be in 1..100, got {jpeg_quality}")
    prepare_out_dir(out_dir, kind=KIND)
    plans = plan_raw_samples(split=split, subset=subset, root=root, clip_length=clip_length)
    dates = sorted({p["date"] for p in plans})
    calibs = {d: parse_calib_cam_to_cam(root / d / "calib_cam_to_cam.txt") for d in dates}
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    jpeg_prefix = scratch_name(out_dir, "jpeg") + "-"
    with tempfile.TemporaryDirectory(prefix=jpeg_prefix, dir=out_dir.parent) as jpeg_dir:
        source = FrameSource(image_format=image_format, verify=verify, jpeg_dir=Path(jpeg_dir))
        if image_format == "jpg":
            # Transcode each frame once (it is stored twice); JPEG sources are kept as they are.
            tasks = sorted({(str(p), str(Path(jpeg_dir) / jpeg_name(p)), jpeg_quality,
                             calibs[plan["date"]].image_size)
                            for plan in plans for p in (*plan["left"], *plan["right"]) if p.suffix == ".png"})
            with get_context("spawn").Pool(max(1, workers)) as pool:
                for _ in tqdm(pool.imap_unordered(transcode_jpeg, tasks, chunksize=4), total=len(tasks),
                              desc="jpeg", unit="frame", disable=not progress):
                    pass

        def make_sample(i: int) -> dict:
            plan = plans[i]
            calib = calibs[plan["date"]]
            sample = {"__key__": plan["key"], "calib.json": json_bytes(calib_record(calib, plan["date"]))}
            for view, paths in (("l", plan["left"]), ("r", plan["right"])):
                for t, path in enumerate(paths):
                    data, ext = source.read(path, calib.image_size)
                    sample[f"{view}{t}.{ext}"] = data
            sample["meta.json"] = json_bytes({
                "drive": plan["drive"], "date": plan["date"], "frames": plan["frames"],
                "window_starts": plan["window_starts"], "clip_length": clip_length, "source": "kitti_raw"})
            return sample

        split_sha = file_sha256(split_path)
        extra = {"kind": KIND, "subset": subset, "clip_length": clip_length,
                 "run_length": 2 * (clip_length - 1), "image_format": image_format,
                 "split": {"path": str(split_path), "sha256": split_sha},
                 "config": {"jpeg_quality": jpeg_quality, "verify": verify, "shards": num_shards,
                            "seed": seed},
                 "drives": {d: sum(1 for p in plans if p["drive"] == d) for d in split.drives(subset)},
                 "num_windows": sum(len(p["window_starts"]) for p in plans)}
        return write_shard_set(out_dir=out_dir, keys=[p["key"] for p in plans], make_sample=make_sample,
                               num_shards=num_shards, seed=seed, extra=extra, progress=progress)
