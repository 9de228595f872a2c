"""Shard writer throughput vs a plain byte copy of the same PNGs (side by side, one run).

    .venv/bin/python bench/shard.py [--frames 50] [--drives 2] [--repeats 7] [--shards 4]

Builds a KITTI-sized tree (375x1242 PNGs of smooth noise, ~1 MB each like KITTI's ~0.9 MB; 200 PNGs,
~210 MB by default), then times, interleaved in every repeat (the order rotates between repeats):

- copy:        read + write every PNG once into a fresh directory, no fsync;
- copy+fsync:  the same with an fsync per file (every output durable, as the shard writer's);
- shard:       ``write_raw_shards`` keeping the PNG bytes (CRC walk, tar, sha256, fsync per tar + index);
- shard-nosync: the same with fsync disabled, the page-cache counterpart of ``copy``.

Fair pairs: the input tree is read once before timing, so every run reads it from the page cache; the
previous run's output is removed and ``os.sync()`` is called (untimed) before each run, so no
writeback of an earlier run overlaps a timed one. Each repeat starts by writing and deleting a scratch
file of 3x the input (untimed): on the dev VM, memory freed a few seconds earlier apparently goes back
to the host (free page reporting) and touching it again costs 4-7x the CPU, which made a 0.1 s copy
take 0.5-0.7 s at random; after the scratch file every run gets recently freed pages. Ratios of the
medians over the repeats, and of the best runs (noise on a shared machine only ever adds time); CPU
seconds (all threads) are printed too. Throughput is in MB of input PNGs per second; the shard writes
each frame up to twice by design (8-frame runs every 4 frames), so its tar bytes per second are
printed too.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from unittest import mock

from mmsf.data.formats.splits import Split, write_split
from mmsf.data.shards.raw_clips import write_raw_shards
from mmsf.synth.kitti_like import make_tree

MB = 1e6


def copy_all(sources: list[Path], dst: Path, *, fsync: bool) -> None:
    dst.mkdir()
    for src in sources:
        data = src.read_bytes()
        with open(dst / f"{src.parents[2].name}_{src.parents[1].name}_{src.name}", "wb") as fh:
            fh.write(data)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())


def warm_free_memory(scratch: Path, nbytes: int) -> None:
    """Write and delete ``nbytes`` of page cache, so the next runs allocate recently freed pages."""
    block = bytes(1 << 20)
    with open(scratch, "wb", buffering=0) as fh:
        for _ in range(nbytes >> 20):
            fh.write(block)
    scratch.unlink()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=50, help="frames per drive and camera")
    parser.add_argument("--drives", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--shards", type=int, default=4)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_DIR")) as tmp:
        tmp = Path(tmp)
        names = make_tree(tmp / "raw", args.drives, args.frames)
        # one split object covering all drives as "train" (bench only: no validation drives needed)
        split = Split(tuple(names), (), (), {n: args.frames for n in names}, str(tmp / "raw"))
        write_split(split, tmp / "split.json")
        sources = sorted((tmp / "raw").rglob("*.png"))
        in_bytes = sum(len(p.read_bytes()) for p in sources)  # also warms the page cache
        out = tmp / "out"
        index = {}

        def shard() -> None:
            index.update(write_raw_shards(split_path=tmp / "split.json", subset="train", root=tmp / "raw",
                                          out_dir=out, num_shards=args.shards, progress=False))

        def shard_nosync() -> None:
            # page-cache twin of `copy`: every fsync / fdatasync of the writer becomes a no-op
            nop = lambda fd: None  # noqa: E731
            with mock.patch("os.fsync", nop), mock.patch("os.fdatasync", nop, create=True):
                shard()

        runs = {"copy": lambda: copy_all(sources, out, fsync=False),
                "copy+fsync": lambda: copy_all(sources, out, fsync=True),
                "shard": shard, "shard-nosync": shard_nosync}
        times: dict[str, list[float]] = {label: [] for label in runs}
        cpu: dict[str, list[float]] = {label: [] for label in runs}
        for r in range(args.repeats):
            warm_free_memory(tmp / "scratch", 3 * in_bytes)
            labels = list(runs)
            for label in labels[r % len(labels):] + labels[: r % len(labels)]:
                shutil.rmtree(out, ignore_errors=True)
                os.sync()  # no writeback of the previous run overlaps this one
                start, start_cpu = time.perf_counter(), time.process_time()
                runs[label]()
                times[label].append(time.perf_counter() - start)
                cpu[label].append(time.process_time() - start_cpu)
        shutil.rmtree(out, ignore_errors=True)
        med = {label: statistics.median(t) for label, t in times.items()}
        best = {label: min(t) for label, t in times.items()}
        out_bytes = sum(s["bytes"] for s in index["shards"])
        print(f"{len(sources)} PNGs, {in_bytes / MB:.1f} MB in, {out_bytes / MB:.1f} MB of tars "
              f"({index['num_samples']} samples, each frame stored {out_bytes / in_bytes:.2f}x); "
              f"medians of {args.repeats} interleaved repeats")
        for label in runs:
            extra = (f", {out_bytes / med[label] / MB:6.0f} MB/s of tar" if label.startswith("shard") else "")
            print(f"{label:13s} {in_bytes / med[label] / MB:6.0f} MB/s of input PNGs (best "
                  f"{in_bytes / best[label] / MB:4.0f}){extra}; cpu {statistics.median(cpu[label]):.2f} s")
        for name, a, b in (("shard-nosync / copy      (both page cache)", "shard-nosync", "copy"),
                           ("shard / copy+fsync       (both durable)   ", "shard", "copy+fsync"),
                           ("shard / copy (durable vs page cache)      ", "shard", "copy")):
            print(f"ratio {name}: {med[b] / med[a]:.2f}x median, {best[b] / best[a]:.2f}x best")


if __name__ == "__main__":
    main()
