"""Monocular sequence inference (``mmsf infer``): frame sources, intrinsics and per-window outputs.

Sliding 5-frame windows with stride 1 as in the released DAVIS / nuScenes scripts (facts §2.5): every
window starts from a fresh state, only its last triplet is kept, and the result is named after the
window's frame index 3 (the centre of the last triplet), so the first three frames and the last frame
of a sequence get no output.
"""

from __future__ import annotations

import glob
import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")
WINDOW = 5
CENTRE = 3  # result of the last triplet, named after the window's frame index 3
# KITTI's focal length relative to the image width (721.5 px / 1242 px); the fallback when the user
# gives no intrinsics (depth is then only roughly metric)
DEFAULT_FX_PER_WIDTH = 721.5377 / 1242.0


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


def iter_frames(source: str) -> tuple[Iterator[tuple[str, np.ndarray]], int | None]:
    """(iterator of (name, RGB uint8 (H, W, 3)), number of frames if known). All frames must share a size."""
    import cv2

    from mmsf.data.kitti_raw import read_image

    files, video = list_frames(source)
    if files is not None:
        if len(files) < WINDOW:
            raise ValueError(f"{source}: found {len(files)} frame(s), need at least {WINDOW}")
        return ((p.name, read_image(p)) for p in files), len(files)
    capture = cv2.VideoCapture(str(video))
    if not capture.isOpened():
        raise ValueError(f"{video}: cannot open as a video (and it is not an image folder)")
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    if total is not None and total < WINDOW:
        raise ValueError(f"{video}: found {total} frame(s), need at least {WINDOW}")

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

    return frames(), total


def windows(frames: Iterator[tuple[str, np.ndarray]], *, source: str) -> Iterator[tuple[int, list]]:
    """Sliding windows of 5 frames, stride 1: yields (index of the window's frame 3, [(name, image)] * 5)."""
    buffer: list[tuple[str, np.ndarray]] = []
    count = 0
    for name, image in frames:
        if buffer and image.shape != buffer[0][1].shape:
            raise ValueError(
                f"{source}: frame {name} has size {image.shape[:2]}, expected {buffer[0][1].shape[:2]}"
            )
        buffer.append((name, image))
        count += 1
        if len(buffer) > WINDOW:
            buffer.pop(0)
        if len(buffer) == WINDOW:
            yield count - WINDOW + CENTRE, list(buffer)
    if count < WINDOW:
        raise ValueError(f"{source}: found {count} frame(s), need at least {WINDOW}")


def resolve_intrinsics(*, intrinsics: str | None, calib: str | None, image_hw: tuple[int, int]) -> np.ndarray:
    """K (3, 3) float64 valid at ``image_hw`` = (H, W) from ``fx,fy,cx,cy``, a KITTI calib file (rescaled
    when its image size differs) or, failing both, KITTI-like defaults (with a warning)."""
    from mmsf import geometry

    if intrinsics and calib:
        raise ValueError("give either --intrinsics or --calib, not both")
    if intrinsics:
        try:
            fx, fy, cx, cy = (float(v) for v in intrinsics.split(","))
        except ValueError:
            raise ValueError(f"--intrinsics {intrinsics!r}: expected four numbers fx,fy,cx,cy") from None
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    if calib:
        from mmsf.data.kitti_raw import parse_calib_cam_to_cam

        cal = parse_calib_cam_to_cam(calib)
        calib_hw = (int(cal.image_size[1]), int(cal.image_size[0]))
        k = np.asarray(cal.k_left, dtype=np.float64)
        if calib_hw != tuple(image_hw):
            log.warning("%s: calibration is for %s, images are %s; rescaling K", calib, calib_hw, image_hw)
            k = np.asarray(geometry.resize_intrinsics(k, calib_hw, tuple(image_hw)), dtype=np.float64)
        return k
    height, width = image_hw
    fx = DEFAULT_FX_PER_WIDTH * width
    log.warning(
        "no --intrinsics/--calib: assuming KITTI-like fx = fy = %.1f px, principal point at the centre", fx
    )
    return np.array([[fx, 0, width / 2.0], [0, fx, height / 2.0], [0, 0, 1]], dtype=np.float64)
