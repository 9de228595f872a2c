"""KITTI Scene Flow 2015: ground-truth PNG encodings, ids and folder layout.

Layout (``data_scene_flow.zip`` and ``data_scene_flow_multiview.zip`` extracted side by side)::

    data_scene_flow/training/
        image_2/%06d_10.png, %06d_11.png      image_3/ (same)
        disp_occ_0/ disp_occ_1/ disp_noc_0/ disp_noc_1/ flow_occ/ flow_noc/ obj_map/   %06d_10.png
    data_scene_flow_calib/training/calib_cam_to_cam/%06d.txt
    data_scene_flow_multiview/training/image_2/%06d_%02d.png  (frames 00..20), image_3/ (same)

Encodings (devkit readme):
* disparity: uint16 single channel, d = value / 256, 0 = invalid;
* flow: uint16 3 channels stored in RGB order (u, v, valid), u = (R - 2^15) / 64; cv2 returns BGR;
* obj_map: integer map, 0 = background, > 0 = foreground object.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mmsf.data.formats.image_header import check_image_size
from mmsf.utils.io import atomic_write_bytes

GT_NAMES = ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1", "flow_occ", "flow_noc", "obj_map")
NUM_TRAINING = 200
# The 40 held-out training images of the released code (identical in both repositories).
VALIDATION_IDS: tuple[int, ...] = (
    2, 34, 35, 36, 37, 38, 39, 40, 41, 42, 77, 78, 79, 80, 81, 83, 99, 100, 101, 102,
    105, 106, 112, 113, 114, 115, 116, 117, 133, 141, 144, 145, 167, 187, 190, 191, 192, 193, 195, 199,
)
TRAIN_IDS: tuple[int, ...] = tuple(i for i in range(NUM_TRAINING) if i not in set(VALIDATION_IDS))
FLOW_OFFSET = 2.0**15
FLOW_SCALE = 64.0
DISP_SCALE = 256.0


def _encode_png(arr: np.ndarray, name: str) -> bytes:
    ok, buf = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError(f"{name}: PNG encoding failed")
    return buf.tobytes()


def _decode_u16(data: bytes, name: str, channels: int) -> np.ndarray:
    if not data:
        raise ValueError(f"{name}: empty file")
    check_image_size(data, name)  # a hostile submission must not make the decoder allocate GBs
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{name}: cannot decode PNG (truncated or not a PNG)")
    if img.dtype != np.uint16:
        raise ValueError(f"{name}: expected a 16-bit PNG, got {img.dtype}")
    got = 1 if img.ndim == 2 else img.shape[2]
    if got != channels:
        raise ValueError(f"{name}: expected {channels} channel(s), got {got}")
    return img


def _read(path: str | Path) -> bytes:
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None


def encode_disp_png(disp: np.ndarray, valid: np.ndarray | None = None) -> bytes:
    """Disparity (px, ``(H, W)``) to KITTI PNG bytes; valid pixels are stored as >= 1 (never 'invalid')."""
    disp = np.asarray(disp, dtype=np.float64)
    if disp.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got {disp.shape}")
    if valid is None:
        valid = np.isfinite(disp) & (disp > 0)
    value = np.clip(np.round(np.nan_to_num(disp) * DISP_SCALE), 1, 65535)
    return _encode_png(np.where(valid, value, 0).astype(np.uint16), "disparity")


def decode_disp_png(data: bytes, name: str) -> tuple[np.ndarray, np.ndarray]:
    """KITTI disparity PNG bytes to (disparity px float32 ``(H, W)``, valid bool ``(H, W)``)."""
    img = _decode_u16(data, name, 1)
    return img.astype(np.float32) / DISP_SCALE, img > 0


def encode_flow_png(flow: np.ndarray, valid: np.ndarray | None = None) -> bytes:
    """Optical flow ``(H, W, 2)`` [u, v] px to KITTI PNG bytes (values clipped, never wrapped)."""
    flow = np.asarray(flow, dtype=np.float64)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be (H, W, 2), got {flow.shape}")
    if valid is None:
        valid = np.isfinite(flow).all(axis=2)
    enc = np.clip(np.round(np.nan_to_num(flow) * FLOW_SCALE + FLOW_OFFSET), 0, 65535)
    # RGB order on disk = (u, v, valid); cv2 writes BGR, so build (valid, v, u).
    bgr = np.stack([valid.astype(np.float64), enc[..., 1], enc[..., 0]], axis=2).astype(np.uint16)
    return _encode_png(bgr, "flow")


def decode_flow_png(data: bytes, name: str) -> tuple[np.ndarray, np.ndarray]:
    """KITTI flow PNG bytes to (flow px float32 ``(H, W, 2)`` [u, v], valid bool ``(H, W)``)."""
    img = _decode_u16(data, name, 3)
    u = (img[..., 2].astype(np.float32) - FLOW_OFFSET) / FLOW_SCALE
    v = (img[..., 1].astype(np.float32) - FLOW_OFFSET) / FLOW_SCALE
    return np.stack([u, v], axis=2), img[..., 0] > 0


def encode_obj_map(obj: np.ndarray) -> bytes:
    obj = np.asarray(obj)
    if obj.ndim != 2:
        raise ValueError(f"obj_map must be (H, W), got {obj.shape}")
    if obj.min(initial=0) < 0 or obj.max(initial=0) > 255:
        raise ValueError("obj_map values must lie in 0..255")
    return _encode_png(obj.astype(np.uint8), "obj_map")


def decode_obj_map(data: bytes, name: str) -> np.ndarray:
    """obj_map PNG bytes to a uint8 ``(H, W)`` map (8- or 16-bit files accepted)."""
    if not data:
        raise ValueError(f"{name}: empty file")
    check_image_size(data, name)  # a hostile submission must not make the decoder allocate GBs
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{name}: cannot decode PNG (truncated or not a PNG)")
    if img.ndim != 2:
        raise ValueError(f"{name}: expected a single-channel obj_map, got shape {img.shape}")
    if img.max(initial=0) > 255:
        raise ValueError(f"{name}: obj_map values above 255")
    return img.astype(np.uint8)


def read_disp_png(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    return decode_disp_png(_read(path), str(path))


def write_disp_png(path: str | Path, disp: np.ndarray, valid: np.ndarray | None = None) -> None:
    atomic_write_bytes(path, encode_disp_png(disp, valid))


def read_flow_png(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    return decode_flow_png(_read(path), str(path))


def write_flow_png(path: str | Path, flow: np.ndarray, valid: np.ndarray | None = None) -> None:
    atomic_write_bytes(path, encode_flow_png(flow, valid))


def read_obj_map(path: str | Path) -> np.ndarray:
    return decode_obj_map(_read(path), str(path))


def write_obj_map(path: str | Path, obj: np.ndarray) -> None:
    atomic_write_bytes(path, encode_obj_map(obj))


def scene_paths(root: str | Path, idx: int) -> dict[str, Path]:
    """Paths of one training scene. ``root`` is the folder holding ``data_scene_flow/`` etc.

    ``root`` may also be ``.../data_scene_flow`` itself (its parent is then used for the siblings).
    Keys: the GT_NAMES, ``image_2_10``, ``image_2_11``, ``image_3_10``, ``image_3_11``, ``calib``.
    """
    root = Path(root)
    if root.name == "data_scene_flow":
        root = root.parent
    train = root / "data_scene_flow" / "training"
    name = f"{idx:06d}_10.png"
    paths = {gt: train / gt / name for gt in GT_NAMES}
    for view in (2, 3):
        for frame in (10, 11):
            paths[f"image_{view}_{frame}"] = train / f"image_{view}" / f"{idx:06d}_{frame}.png"
    paths["calib"] = root / "data_scene_flow_calib" / "training" / "calib_cam_to_cam" / f"{idx:06d}.txt"
    return paths


def multiview_image_path(root: str | Path, idx: int, view: int, frame: int) -> Path:
    """``root/data_scene_flow_multiview/training/image_<view>/<idx:06d>_<frame:02d>.png``."""
    if view not in (2, 3):
        raise ValueError(f"view must be 2 or 3, got {view}")
    if not 0 <= frame <= 20:
        raise ValueError(f"multiview frame must be in 0..20, got {frame}")
    root = Path(root)
    if root.name == "data_scene_flow_multiview":
        root = root.parent
    return root / "data_scene_flow_multiview" / "training" / f"image_{view}" / f"{idx:06d}_{frame:02d}.png"
