"""KITTI raw: calibration files, drive trees and images.

Expected tree (the layout ``unzip`` of the official archives produces)::

    <root>/<date>/calib_cam_to_cam.txt
    <root>/<date>/<date>_drive_<NNNN>_sync/
        image_02/data/0000000000.png ...   (left colour)
        image_02/timestamps.txt
        image_03/data/0000000000.png ...   (right colour)
        image_03/timestamps.txt

Frame names are 10-digit, 0-based and contiguous; image_02 and image_03 hold the same frames.
Other streams (image_00/01, velodyne) are not needed and not checked; the OXTS packets and the
rigid calibrations (camera poses) are read by :mod:`mmsf.data.formats.oxts`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mmsf.data.formats.image_header import MAX_PIXELS, check_image_size
from mmsf.utils.io import atomic_write_text, read_bounded, read_lines

DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_sync$")
FRAME_RE = re.compile(r"^(\d{10})\.(png|jpg)$")
CAMERAS = ("00", "01", "02", "03")


@dataclass(frozen=True)
class Calibration:
    """Rectified colour-camera calibration: K valid at ``image_size`` = (W, H), baseline in metres."""

    k_left: np.ndarray
    k_right: np.ndarray
    baseline: float
    image_size: tuple[int, int]
    source: str


def _parse_kv(path: Path) -> dict[str, np.ndarray]:
    values: dict[str, np.ndarray] = {}
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: calibration file not found") from None
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise ValueError(f"{path}:{n}: expected 'KEY: values', got {line!r}")
        key, rest = line.split(":", 1)
        try:
            values[key.strip()] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            continue  # non-numeric entries such as calib_time
    return values


def parse_calib_file(path: str | Path) -> dict[str, np.ndarray]:
    """Every numeric ``KEY: values`` line of a KITTI calibration file (non-numeric ones skipped)."""
    return _parse_kv(Path(path))


def _get(values: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    if key not in values:
        raise ValueError(f"{path}: missing calibration key {key!r}")
    if values[key].size != size:
        raise ValueError(f"{path}: key {key!r} has {values[key].size} values, expected {size}")
    return values[key]


def parse_calib_cam_to_cam(path: str | Path) -> Calibration:
    """Parse ``calib_cam_to_cam.txt``: K = P_rect_02[:3,:3], baseline = (P02[0,3] - P03[0,3]) / fx."""
    path = Path(path)
    values = _parse_kv(path)
    p2 = _get(values, "P_rect_02", 12, path).reshape(3, 4)
    p3 = _get(values, "P_rect_03", 12, path).reshape(3, 4)
    size = _get(values, "S_rect_02", 2, path)
    fx = p2[0, 0]
    if fx <= 0:
        raise ValueError(f"{path}: P_rect_02 has a non-positive focal length {fx}")
    baseline = float((p2[0, 3] - p3[0, 3]) / fx)
    if baseline <= 0:
        raise ValueError(f"{path}: non-positive stereo baseline {baseline} from P_rect_02/P_rect_03")
    return Calibration(
        k_left=p2[:, :3].copy(),
        k_right=p3[:, :3].copy(),
        baseline=baseline,
        image_size=(int(round(size[0])), int(round(size[1]))),
        source=str(path),
    )


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6e}" for v in np.asarray(values).ravel())


def write_calib_cam_to_cam(
    path: str | Path, *, k: np.ndarray, baseline: float, image_size: tuple[int, int]
) -> None:
    """Write a KITTI-style ``calib_cam_to_cam.txt`` for an ideal rectified rig (atomic).

    Cameras 00/02 sit at the reference position, 01/03 ``baseline`` metres to the right, as in
    KITTI's P_rect convention (P[0,3] = -fx * tx). Unrectified entries are the rectified ones.
    """
    k = np.asarray(k, dtype=np.float64)
    w, h = image_size
    lines = ["calib_time: 01-Jan-2000 00:00:00", "corner_dist: 9.950000e-02"]
    for cam in CAMERAS:
        tx = baseline if cam in ("01", "03") else 0.0
        p = np.concatenate([k, np.array([[-k[0, 0] * tx], [0.0], [0.0]])], axis=1)
        lines += [
            f"S_{cam}: {_fmt([w, h])}",
            f"K_{cam}: {_fmt(k)}",
            f"D_{cam}: {_fmt(np.zeros(5))}",
            f"R_{cam}: {_fmt(np.eye(3))}",
            f"T_{cam}: {_fmt([-tx, 0.0, 0.0])}",
            f"S_rect_{cam}: {_fmt([w, h])}",
            f"R_rect_{cam}: {_fmt(np.eye(3))}",
            f"P_rect_{cam}: {_fmt(p)}",
        ]
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_timestamps(path: str | Path) -> list[str]:
    """Lines of a ``timestamps.txt`` (empty lines kept: KITTI has some, and they are gaps)."""
    path = Path(path)
    return read_lines(path, what="timestamps file")


def decode_image_bgr(data: bytes, name: str, *, max_pixels: int | None = MAX_PIXELS) -> np.ndarray:
    """Decode PNG/JPEG bytes to uint8 BGR ``(H, W, 3)`` (gray / BGRA converted); a bad image, or one of
    more than ``max_pixels`` (None: no limit) by its header, raises ValueError naming ``name``."""
    if not data:
        raise ValueError(f"{name}: empty image file")
    check_image_size(data, name, max_pixels=max_pixels)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{name}: cannot decode image (truncated or not a PNG/JPEG)")
    if img.dtype != np.uint8:
        raise ValueError(f"{name}: expected an 8-bit image, got {img.dtype}")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


def decode_image(data: bytes, name: str, *, max_pixels: int | None = MAX_PIXELS) -> np.ndarray:
    """Decode PNG/JPEG bytes to uint8 RGB ``(H, W, 3)``; a bad or oversized image raises naming ``name``."""
    return cv2.cvtColor(decode_image_bgr(data, name, max_pixels=max_pixels), cv2.COLOR_BGR2RGB)


def read_image(path: str | Path, *, max_pixels: int | None = MAX_PIXELS) -> np.ndarray:
    """The RGB uint8 image at ``path``, its size checked on the header first (``decode_image``); only a
    regular file is read, of at most 8 bytes per allowed pixel (an uncompressed 16-bit RGBA image)."""
    path = Path(path)
    if max_pixels is None:
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: image not found") from None
    else:
        data = read_bounded(path, max_bytes=8 * max_pixels + (1 << 20), what="image")
    return decode_image(data, str(path), max_pixels=max_pixels)


@dataclass(frozen=True)
class Drive:
    date: str
    name: str
    path: Path
    frames: tuple[int, ...]
    left_paths: tuple[Path, ...]
    right_paths: tuple[Path, ...]


def drive_date(name: str) -> str:
    """``2011_09_26_drive_0001_sync`` -> ``2011_09_26``; a bad name raises."""
    m = DRIVE_RE.match(name)
    if not m:
        raise ValueError(f"{name!r} is not a KITTI raw drive name (<date>_drive_<NNNN>_sync)")
    return m.group(1)


def find_drives(root: str | Path) -> list[tuple[str, str, Path]]:
    """All (date, drive name, path) under ``root/<date>/``, sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: KITTI raw root is not a directory")
    found = []
    for date_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        for d in sorted(date_dir.iterdir()):
            m = DRIVE_RE.match(d.name)
            if d.is_dir() and m and m.group(1) == date_dir.name:
                found.append((date_dir.name, d.name, d))
    return found


def list_frames(image_dir: Path) -> tuple[list[int], list[Path]]:
    """Sorted frame indices and paths of ``image_dir/data/*.png|jpg``."""
    data = image_dir / "data"
    if not data.is_dir():
        raise FileNotFoundError(f"{data}: image folder missing")
    items = []
    for p in data.iterdir():
        m = FRAME_RE.match(p.name)
        if m:
            items.append((int(m.group(1)), p))
    items.sort()
    return [i for i, _ in items], [p for _, p in items]


def read_drive(root: str | Path, name: str) -> Drive:
    """Index one drive, checking that image_02/03 hold the same contiguous 0-based frames."""
    date = drive_date(name)
    path = Path(root) / date / name
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: drive folder not found")
    left_idx, left = list_frames(path / "image_02")
    right_idx, right = list_frames(path / "image_03")
    if not left_idx:
        raise ValueError(f"{path / 'image_02' / 'data'}: no frames")
    if left_idx != list(range(len(left_idx))):
        missing = sorted(set(range(left_idx[-1] + 1)) - set(left_idx))
        raise ValueError(f"{path / 'image_02' / 'data'}: frames not contiguous, missing {missing[:10]}")
    if right_idx != left_idx:
        raise ValueError(
            f"{path}: image_02 has {len(left_idx)} frames but image_03 has {len(right_idx)} "
            f"(or different indices)"
        )
    stamps = read_timestamps(path / "image_02" / "timestamps.txt")
    if len(stamps) < len(left_idx):
        raise ValueError(
            f"{path / 'image_02' / 'timestamps.txt'}: {len(stamps)} lines for {len(left_idx)} frames"
        )
    return Drive(date, name, path, tuple(left_idx), tuple(left), tuple(right))
