"""Inputs of ``mmsf infer``: frame sources (image folder, glob, video), the camera (``--intrinsics``,
``--calib`` or KITTI-like defaults) and the network resolution, with the resampling to it."""

from __future__ import annotations

import glob
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from mmsf import geometry
from mmsf.data.formats.kitti_raw import MAX_PIXELS, parse_calib_cam_to_cam, read_image
from mmsf.evaluation import loading
from mmsf.models.checkpoint import CheckpointRecord

log = logging.getLogger(__name__)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")
WINDOW = 5
CENTRE = 3  # result of the last triplet, named after the window's frame index 3
MIN_FRAMES = {"stream": 3, "window": WINDOW}
# KITTI's focal length relative to the image width (721.5 px / 1242 px); the fallback when the user
# gives no intrinsics (depth is then only roughly metric)
DEFAULT_FX_PER_WIDTH = 721.5377 / 1242.0
# Training resolution of every preset in the paper's recipe (§4, "256 x 832"), used when a checkpoint
# stores no config (e.g. one converted by ``mmsf import-official``).
PRESET_TRAINING_HW = {
    name: (256, 832)
    for name in ("official", "mmsf", "baseline_2frame", "three_frame_no_lstm", "lstm_no_warp",
                 "lstm_backward_warp")
}


@dataclass
class FrameSource:
    """Frames of one input: ``frames`` yields (name, RGB uint8 (H, W, 3)); ``total``, ``fps`` if known."""

    source: str
    frames: Iterator[tuple[str, np.ndarray]]
    total: int | None
    fps: float | None
    is_video: bool
    min_frames: int  # checked when the frames run out (raise it before iterating to ask for more)

    def require(self, min_frames: int, *, why: str = "") -> None:
        """Ask for at least ``min_frames`` (checked now when the count is known, else at the end)."""
        if self.total is not None and self.total < min_frames:
            raise ValueError(f"{self.source}: found {self.total} frame(s), need at least {min_frames}{why}")
        self.min_frames = max(self.min_frames, min_frames)


def list_frames(source: str) -> tuple[list[Path] | None, Path | None]:
    """Resolve ``source``: a folder of images, a glob pattern, or a video file.

    Returns (sorted image paths, None) or (None, video path). Errors name the source.
    """
    path = Path(source)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise FileNotFoundError(f"{path}: no image files ({', '.join(IMAGE_SUFFIXES)})")
        return files, None
    if any(ch in source for ch in "*?["):
        files = sorted(Path(p) for p in glob.glob(source) if Path(p).suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise FileNotFoundError(f"{source}: the pattern matches no image files")
        return files, None
    if path.is_file():
        return None, path
    raise FileNotFoundError(f"{source}: no such folder, pattern or video file")


def open_source(source: str, *, min_frames: int = WINDOW, max_pixels: int = MAX_PIXELS) -> FrameSource:
    """Open an image folder, glob or video (any container cv2 reads). Errors name the input: a missing
    source, an unreadable frame, a frame whose size differs from the first, fewer than ``min_frames``, a
    frame of more than ``max_pixels`` (checked on the image header or the video's stream info, before
    decoding). A video that ends before the frame count its container gives is a warning."""
    files, video = list_frames(source)
    if files is not None:
        if len(files) < min_frames:
            raise ValueError(f"{source}: found {len(files)} frame(s), need at least {min_frames}")
        named = ((p.name, read_image(p, max_pixels=max_pixels)) for p in files)
        out = FrameSource(source, iter(()), len(files), None, False, min_frames)
        out.frames = _same_size(named, out)
        return out
    capture = cv2.VideoCapture(str(video))
    if not capture.isOpened():
        raise ValueError(f"{video}: cannot open as a video (and it is not an image folder or pattern)")
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    fps = float(capture.get(cv2.CAP_PROP_FPS)) or None
    width, height = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
    if width * height > max_pixels:
        capture.release()
        raise ValueError(f"{video}: {width}x{height} px frames ({width * height / 1e6:.1f} MP) are more than "
                         f"the {max_pixels / 1e6:g} MP a frame may have; refusing to decode them")
    if total is not None and total < min_frames:
        capture.release()
        raise ValueError(f"{video}: found {total} frame(s), need at least {min_frames}")

    def frames() -> Iterator[tuple[str, np.ndarray]]:
        index = 0
        try:
            while True:
                ok, bgr = capture.read()
                if not ok:
                    break
                yield f"{video.name}#{index}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                index += 1
        finally:
            capture.release()
        if total is not None and index < total:
            log.warning("%s: the video ended after %d of the %d frames its container announces "
                        "(truncated or damaged?)", video, index, total)

    out = FrameSource(str(video), iter(()), total, fps, True, min_frames)
    out.frames = _same_size(frames(), out)
    return out


def _same_size(frames, info: FrameSource) -> Iterator[tuple[str, np.ndarray]]:
    source = info.source
    first = None
    count = 0
    for name, image in frames:
        if first is None:
            first = (name, image.shape)
        elif image.shape != first[1]:
            raise ValueError(f"{source}: frame {name} has size {image.shape[:2]}, expected {first[1][:2]} "
                             f"like the first frame {first[0]}")
        count += 1
        yield name, image
    if count == 0:
        raise ValueError(f"{source}: no decodable frames")
    if count < info.min_frames:
        raise ValueError(f"{source}: found {count} frame(s), need at least {info.min_frames}")


def windows(frames: Iterator[tuple[str, np.ndarray]], *, source: str) -> Iterator[tuple[int, list]]:
    """Sliding windows of 5 frames, stride 1: yields (index of the window's frame 3, [(name, image)] * 5)."""
    buffer: list[tuple[str, np.ndarray]] = []
    count = 0
    for name, image in frames:
        buffer = [*buffer[-(WINDOW - 1):], (name, image)]
        count += 1
        if len(buffer) == WINDOW:
            yield count - WINDOW + CENTRE, list(buffer)
    if count < WINDOW:
        raise ValueError(f"{source}: found {count} frame(s), need at least {WINDOW}")


# Sane pinhole intrinsics relative to the image (W, H): a focal length between 0.05 and 100 image widths
# (fields of view of ~170 deg down to ~0.6 deg; KITTI's is 0.58 W) and a principal point no farther than
# half the image outside it. Anything else is a typo (a missing comma, a value in metres or in
# normalised units) that would give depth and scene flow off by orders of magnitude.
FOCAL_RANGE = (0.05, 100.0)
PRINCIPAL_MARGIN = 0.5


def check_intrinsics(k: np.ndarray, *, what: str, image_hw: tuple[int, int] | None = None) -> np.ndarray:
    """``k`` (3, 3) with finite, positive fx, fy, cx, cy and, given ``image_hw`` = (H, W), focal lengths
    and a principal point in the ranges above; else a ValueError naming ``what``."""
    fx, fy, cx, cy = float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    values = {"fx": fx, "fy": fy, "cx": cx, "cy": cy}
    bad = [f"{n}={v}" for n, v in values.items() if not math.isfinite(v) or v <= 0]
    if bad:
        raise ValueError(f"{what}: intrinsics must be finite and positive, got {', '.join(bad)}")
    if image_hw is None:
        return k
    height, width = image_hw
    size = max(height, width)
    lo, hi = FOCAL_RANGE[0] * size, FOCAL_RANGE[1] * size
    bad = [f"{n}={v:g}" for n, v in (("fx", fx), ("fy", fy)) if not lo <= v <= hi]
    if bad:
        raise ValueError(f"{what}: {', '.join(bad)} px is not a focal length for {width}x{height} px images "
                         f"(expected {lo:g}..{hi:g} px, {FOCAL_RANGE[0]:g}..{FOCAL_RANGE[1]:g} x the larger "
                         f"side)")
    bad = [f"{n}={v:g}" for n, v, extent in (("cx", cx, width), ("cy", cy, height))
           if not -PRINCIPAL_MARGIN * extent <= v <= (1 + PRINCIPAL_MARGIN) * extent]
    if bad:
        raise ValueError(f"{what}: principal point {', '.join(bad)} px lies far outside the "
                         f"{width}x{height} px images (expected within half an image of them)")
    return k


def resolve_intrinsics(*, intrinsics: str | None, calib: str | None,
                       image_hw: tuple[int, int] | None) -> np.ndarray:
    """K (3, 3) float64 valid at ``image_hw`` = (H, W) from ``fx,fy,cx,cy``, a KITTI calib file (rescaled
    when its image size differs) or, failing both, KITTI-like defaults (with a warning)."""
    if intrinsics and calib:
        raise ValueError("give either --intrinsics or --calib, not both")
    if intrinsics:
        try:
            fx, fy, cx, cy = (float(v) for v in intrinsics.split(","))
        except ValueError:
            raise ValueError(f"--intrinsics {intrinsics!r}: expected four numbers fx,fy,cx,cy") from None
        k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
        return check_intrinsics(k, what=f"--intrinsics {intrinsics!r}", image_hw=image_hw)
    if calib:
        cal = parse_calib_cam_to_cam(calib)
        calib_hw = (int(cal.image_size[1]), int(cal.image_size[0]))
        k = np.asarray(cal.k_left, dtype=np.float64)
        if calib_hw != tuple(image_hw):
            log.warning("%s: calibration is for %s, images are %s; rescaling K", calib, calib_hw, image_hw)
            k = np.asarray(geometry.resize_intrinsics(k, calib_hw, tuple(image_hw)), dtype=np.float64)
        return check_intrinsics(k, what=f"--calib {calib}", image_hw=image_hw)
    height, width = image_hw
    fx = DEFAULT_FX_PER_WIDTH * width
    log.warning(
        "no --intrinsics/--calib: assuming KITTI-like fx = fy = %.1f px, principal point at the centre", fx
    )
    return np.array([[fx, 0, width / 2.0], [0, fx, height / 2.0], [0, 0, 1]], dtype=np.float64)


def network_resolution(record: CheckpointRecord, *, height: int | None, width: int | None) -> tuple[int, int]:
    """The network's input size: ``--height``/``--width``, else the checkpoint's stored config, else the
    preset's training resolution (logged, so the user sees where it came from)."""
    if (height is None) != (width is None):
        raise ValueError("give both --height and --width, or neither")
    if height is not None or record.config is not None:
        return loading.network_hw(record.extra, height=height, width=width, checkpoint=record.path)
    preset = record.spec.get("preset", "")
    if preset not in PRESET_TRAINING_HW:
        raise ValueError(f"{record.path}: no stored config and no known training resolution for preset "
                         f"{preset!r}; pass --height and --width")
    hw = PRESET_TRAINING_HW[preset]
    log.info("input resolution %dx%d: the %r preset's training resolution (the checkpoint %s stores no "
             "config; --height/--width override)", hw[0], hw[1], preset, record.path)
    return hw


def resize_frame(frame: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """``(B, 3, H, W)`` -> ``(B, 3, *hw)``, bilinear with corners aligned: the resampling and the
    intrinsics convention of the evaluation loader (``exact_intrinsics``), see ``network_intrinsics``."""
    return F.interpolate(frame, size=hw, mode="bilinear", align_corners=True)


def network_intrinsics(k: np.ndarray, image_hw: tuple[int, int], hw: tuple[int, int]) -> np.ndarray:
    """K at the network resolution for ``resize_frame``: corner pixel centres map onto each other, so
    fx, cx scale by (W' - 1) / (W - 1) and fy, cy by (H' - 1) / (H - 1)."""
    sx = (hw[1] - 1) / max(image_hw[1] - 1, 1)
    sy = (hw[0] - 1) / max(image_hw[0] - 1, 1)
    return np.asarray(geometry.scale_intrinsics(np.asarray(k, dtype=np.float64), sx, sy), dtype=np.float64)
