"""Loader throughput vs bare cv2 decoding of the same bytes (side by side, one run).

    .venv/bin/python bench/loader.py [--frames 16] [--samples 24] [--workers 2]

Builds shards of KITTI-sized 375x1242 noise PNGs (a few clips) and measures 5-frame stereo samples
per second (10 PNG decodes each):
  (a) bare: ``--workers`` processes each running ``cv2.imdecode`` on the 10 PNGs of a sample;
  (b) mmsf loader, ``--workers`` workers, decode only (full resolution, no augmentation);
  (c) mmsf loader, ``--workers`` workers, the training recipe (370x1224 crop, flip, scale-crop-resize
      to 256x832, photometric);
each of (b), (c) with float32 output (the default: frames in [0, 1]) and with uint8 output (levels +
per-channel tables, normalised on the training device by ``ClipBatch.normalised``).
Rates are steady state: timing starts at the first sample (worker start-up excluded in all).
A second ratio compares CPU seconds per sample (all processes; fixed costs removed with a 2-sample
run), which stays meaningful when other work shares the cores and the rates do not.
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from mmsf.data.formats.splits import Split, write_split
from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import make_loader
from mmsf.data.shards.index import shard_urls
from mmsf.data.shards.raw_clips import write_raw_shards
from mmsf.synth.kitti_like import make_tree


def _decode_worker(args) -> tuple[float, float, float]:
    pngs, repeats = args
    cv2.setNumThreads(1)
    for data in pngs:  # warm-up
        cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        for data in pngs:
            cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return start, time.perf_counter(), (time.process_time() - cpu) / repeats


def bare_rate(pngs: list[bytes], samples: int, workers: int) -> tuple[float, float]:
    """(samples/s, CPU s per sample)."""
    per_worker = -(-samples // workers)
    with mp.get_context("spawn").Pool(workers) as pool:
        spans = pool.map(_decode_worker, [(pngs, per_worker)] * workers)
    rate = per_worker * workers / (max(e for _, e, _ in spans) - min(s for s, _, _ in spans))
    return rate, float(np.mean([c for _, _, c in spans]))


def _cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system  # workers count once joined


def loader_rate(urls: list[str], cfg: LoaderConfig) -> tuple[float, float]:
    """(samples/s, CPU s per sample) of the loader: main process and its (joined) workers."""
    start, count = None, 0
    cpu = _cpu_seconds()
    for batch in make_loader(urls, cfg):
        if start is None:
            start = time.perf_counter()
            continue
        count += len(batch.keys)
    rate = count / (time.perf_counter() - start)
    cpu = _cpu_seconds() - cpu
    fixed = _cpu_seconds()
    for _ in make_loader(urls, dataclasses.replace(cfg, epoch_samples=2)):
        pass
    fixed = _cpu_seconds() - fixed
    return rate, (cpu - fixed) / (cfg.epoch_samples - 2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=16, help="frames of the one benchmark drive")
    parser.add_argument("--samples", type=int, default=40, help="5-frame stereo samples timed per method")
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
        bare, bare_cpu = bare_rate(pngs, args.samples, args.workers)
        rows = [(f"{name}, {output} output", loader_rate(urls, dataclasses.replace(cfg, output=output)))
                for name, cfg in (("decode only", decode_cfg), ("training augment", train_cfg))
                for output in ("float32", "uint8")]
    print(f"{args.workers} processes, 5-frame stereo samples (10 PNGs of 375x1242, "
          f"{sum(map(len, pngs)) / 10 / 1e6:.2f} MB each); target ratio >= 0.8:")
    print(f"  {'bare cv2.imdecode':34s} {bare:6.2f} samples/s{'':14s}{bare_cpu * 1e3:6.1f} ms CPU/sample")
    for name, (rate, cpu) in rows:
        print(f"  {'mmsf loader, ' + name:34s} {rate:6.2f} samples/s ratio {rate / bare:.2f}x   "
              f"{cpu * 1e3:6.1f} ms CPU/sample ratio {bare_cpu / cpu:.2f}x")


if __name__ == "__main__":
    main()
