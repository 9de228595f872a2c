"""Loader throughput vs bare cv2 decoding of the same bytes (side by side, one run).

    .venv/bin/python bench/loader.py [--frames 16] [--samples 24] [--workers 2]

Builds shards of KITTI-sized 375x1242 noise PNGs (a few clips) and measures 5-frame stereo samples
per second (10 PNG decodes each):
  (a) bare: ``--workers`` processes each running ``cv2.imdecode`` on the 10 PNGs of a sample;
  (b) mmsf loader, ``--workers`` workers, decode only (full resolution, no augmentation);
  (c) mmsf loader, ``--workers`` workers, the training recipe (370x1224 crop, flip, scale-crop-resize
      to 256x832, photometric).
Rates are steady state: timing starts at the first sample (worker start-up excluded in all three).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from shard import make_tree  # noqa: E402

from mmsf.data.loader import LoaderConfig, make_loader  # noqa: E402
from mmsf.data.shards import shard_urls, write_raw_shards  # noqa: E402
from mmsf.data.splits import Split, write_split  # noqa: E402


def _decode_worker(args) -> tuple[float, float]:
    pngs, repeats = args
    cv2.setNumThreads(1)
    for data in pngs:  # warm-up
        cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    start = time.perf_counter()
    for _ in range(repeats):
        for data in pngs:
            cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return start, time.perf_counter()


def bare_rate(pngs: list[bytes], samples: int, workers: int) -> float:
    per_worker = -(-samples // workers)
    with mp.get_context("spawn").Pool(workers) as pool:
        spans = pool.map(_decode_worker, [(pngs, per_worker)] * workers)
    return per_worker * workers / (max(e for _, e in spans) - min(s for s, _ in spans))


def loader_rate(urls: list[str], cfg: LoaderConfig) -> float:
    start, count = None, 0
    for batch in make_loader(urls, cfg):
        if start is None:
            start = time.perf_counter()
            continue
        count += len(batch.keys)
    return count / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=16, help="frames of the one benchmark drive")
    parser.add_argument("--samples", type=int, default=24, help="5-frame stereo samples timed per method")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_DIR")) as tmp:
        tmp = Path(tmp)
        names = make_tree(tmp / "raw", 1, args.frames)
        split = Split(tuple(names), (), (), {names[0]: args.frames}, str(tmp / "raw"))
        write_split(split, tmp / "split.json")
        write_raw_shards(split_path=tmp / "split.json", subset="train", root=tmp / "raw",
                         out_dir=tmp / "shards", num_shards=2 * args.workers, progress=False)
        urls = shard_urls(tmp / "shards")
        drive = tmp / "raw" / "2011_09_26" / names[0]
        pngs = [(drive / cam / "data" / f"{f:010d}.png").read_bytes() for cam in ("image_02", "image_03")
                for f in range(5)]
        common = dict(frames=5, num_workers=args.workers, resampled=True, epoch_samples=args.samples + 1,
                      shuffle_buffer=0)
        decode_cfg = LoaderConfig(height=375, width=1242, augment=False, **common)
        train_cfg = LoaderConfig(height=256, width=832, crop_hw=(370, 1224), augment=True, **common)
        bare = bare_rate(pngs, args.samples, args.workers)
        decode = loader_rate(urls, decode_cfg)
        train = loader_rate(urls, train_cfg)
    print(f"{args.workers} processes, 5-frame stereo samples (10 PNGs of 375x1242, "
          f"{sum(map(len, pngs)) / 10 / 1e6:.2f} MB each) per second:")
    print(f"  bare cv2.imdecode:                {bare:6.2f} samples/s")
    print(f"  mmsf loader, decode only:         {decode:6.2f} samples/s   ratio {decode / bare:.2f}x")
    print(f"  mmsf loader, training augment:    {train:6.2f} samples/s   ratio {train / bare:.2f}x")


if __name__ == "__main__":
    main()
