"""Shard writer throughput vs a plain byte copy of the same PNGs (side by side, one run).

    .venv/bin/python bench/shard.py [--frames 24] [--drives 1] [--repeats 2]

Builds a KITTI-sized tree (375x1242 PNGs of smooth noise, ~1 MB each, like KITTI's ~0.9 MB), then
times (a) `write_raw_shards` keeping the PNG bytes (CRC check, tar, sha256, fsync per shard; into a
fresh directory each repeat) and
(b) copying every PNG once (read + write, with and without an fsync per file). Each frame is stored
twice by design (runs of 8 frames every 4), so two ratios are printed: input PNG bytes per second
(frames sharded per second) and tar bytes written per second.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mmsf.data.kitti_raw import write_calib_cam_to_cam  # noqa: E402
from mmsf.data.shards import write_raw_shards  # noqa: E402
from mmsf.data.splits import Split, write_split  # noqa: E402

SIZE = (1242, 375)
K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])


def kitti_like_png(rng: np.random.Generator) -> bytes:
    """A 375x1242 PNG of smooth structure + pixel noise (compresses about like a KITTI frame)."""
    w, h = SIZE
    low = rng.integers(0, 256, size=(h // 8 + 1, w // 8 + 1, 3)).astype(np.float32)
    img = cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC) + rng.normal(0, 6, size=(h, w, 3))
    ok, buf = cv2.imencode(".png", np.clip(img, 0, 255).astype(np.uint8))
    assert ok
    return buf.tobytes()


def make_tree(root: Path, drives: int, frames: int) -> list[str]:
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


def copy_all(root: Path, dst: Path, fsync: bool) -> int:
    total = 0
    for src in sorted(root.rglob("*.png")):
        data = src.read_bytes()
        out = dst / f"{src.parents[2].name}_{src.parents[1].name}_{src.name}"
        with open(out, "wb") as fh:
            fh.write(data)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        total += len(data)
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--drives", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_DIR")) as tmp:
        tmp = Path(tmp)
        names = make_tree(tmp / "raw", args.drives, args.frames)
        # one split object covering all drives as "train" (bench only: no validation drives needed)
        split = Split(tuple(names), (), (), {n: args.frames for n in names}, str(tmp / "raw"))
        write_split(split, tmp / "split.json")
        best = {"shard": float("inf"), "copy": float("inf"), "copy_fsync": float("inf")}
        for _ in range(args.repeats):
            for label, fsync in (("copy", False), ("copy_fsync", True)):
                (tmp / label).mkdir(exist_ok=True)
                t = time.perf_counter()
                in_bytes = copy_all(tmp / "raw", tmp / label, fsync)
                best[label] = min(best[label], time.perf_counter() - t)
                shutil.rmtree(tmp / label)
            t = time.perf_counter()
            index = write_raw_shards(split_path=tmp / "split.json", subset="train", root=tmp / "raw",
                                     out_dir=tmp / "shards", num_shards=4, progress=False)
            best["shard"] = min(best["shard"], time.perf_counter() - t)
            # like the copies' rmtree: removing the previous set is not part of the timed write
            shutil.rmtree(tmp / "shards")
        out_bytes = sum(s["bytes"] for s in index["shards"])
        mb = 1e6
        print(f"{2 * args.drives * args.frames} PNGs, {in_bytes / mb:.1f} MB in, {out_bytes / mb:.1f} MB of "
              f"tars ({index['num_samples']} samples, each frame stored {out_bytes / in_bytes:.2f}x)")
        for label in ("copy", "copy_fsync"):
            print(f"plain copy{' + fsync per file' if label == 'copy_fsync' else ''}: "
                  f"{in_bytes / best[label] / mb:8.1f} MB/s")
        print(f"mmsf shard (png bytes kept):  {in_bytes / best['shard'] / mb:8.1f} MB/s of input PNGs, "
              f"{out_bytes / best['shard'] / mb:.1f} MB/s of tar written")
        for label in ("copy", "copy_fsync"):
            print(f"ratio vs {label:10s}: input {best[label] / best['shard']:.2f}x, "
                  f"written bytes {out_bytes / best['shard'] / (in_bytes / best[label]):.2f}x")


if __name__ == "__main__":
    main()
