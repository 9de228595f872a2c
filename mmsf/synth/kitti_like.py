"""A KITTI-sized raw tree of noise PNGs, for the shard, loader and GPU benchmarks.

``make_tree(root, drives, frames)`` writes ``root/2011_09_26/<drive>/image_0{2,3}/data/*.png`` (375x1242
PNGs of smooth structure + pixel noise, which compress about like KITTI's ~0.9 MB frames), the date's
``calib_cam_to_cam.txt`` and the timestamps: the layout ``mmsf.data.shards.raw_clips`` reads. Only sizes
and byte counts matter here; the images have no geometry (``mmsf.synth.world`` renders a real one).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mmsf.data.formats.kitti_raw import write_calib_cam_to_cam

SIZE = (1242, 375)
K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])


def kitti_like_png(rng: np.random.Generator) -> bytes:
    """A 375x1242 PNG of smooth structure + pixel noise (compresses about like a KITTI frame)."""
    w, h = SIZE
    low = rng.integers(0, 256, size=(h // 8 + 1, w // 8 + 1, 3)).astype(np.float32)
    img = cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC) + rng.normal(0, 6, size=(h, w, 3))
    ok, buf = cv2.imencode(".png", np.clip(img, 0, 255).astype(np.uint8))
    if not ok:
        raise RuntimeError("PNG encoding of a noise frame failed")
    return buf.tobytes()


def make_tree(root: Path, drives: int, frames: int) -> list[str]:
    """Write ``drives`` drives of ``frames`` stereo frames under ``root``; -> the drive names."""
    rng = np.random.default_rng(0)
    pool = [kitti_like_png(rng) for _ in range(8)]  # reuse a few encodings: generating is the slow part
    names = []
    for d in range(drives):
        name = f"2011_09_26_drive_{d + 1:04d}_sync"
        names.append(name)
        write_calib_cam_to_cam(root / "2011_09_26" / "calib_cam_to_cam.txt", k=K, baseline=0.54,
                               image_size=SIZE)
        for cam in ("image_02", "image_03"):
            folder = root / "2011_09_26" / name / cam
            (folder / "data").mkdir(parents=True, exist_ok=True)
            for f in range(frames):
                (folder / "data" / f"{f:010d}.png").write_bytes(pool[(f * 3 + d + len(cam)) % len(pool)])
            (folder / "timestamps.txt").write_text("".join(f"t{f}\n" for f in range(frames)))
    return names
