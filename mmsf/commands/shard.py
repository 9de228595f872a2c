"""``mmsf shard``: write the clips of one split subset into deterministic WebDataset shards.

Each sample stores a run of 2(L-1) consecutive stereo frames (8 for L = 5) starting every L-1 frames
and owns the L-1 windows that start in its first half, so the loader reaches every L-frame window of
a drive while each frame is stored at most twice (see ``mmsf.data.shards.index``).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--split", required=True, type=Path, help="split manifest from `mmsf split`")
    parser.add_argument("--subset", required=True, choices=("train", "val", "all"),
                        help="which drives to shard (all = val + train, the raw clips of fine-tuning)")
    parser.add_argument("--root", required=True, type=Path, help="KITTI raw tree (ROOT/<date>/<drive>/...)")
    parser.add_argument("--out", required=True, type=Path,
                        help="shard set directory (replaced atomically; an existing folder only if it "
                             "holds nothing but an mmsf shard set)")
    parser.add_argument("--shards", type=int, default=8,
                        help="number of tars; use at least ranks x loader workers (default 8)")
    parser.add_argument("--image-format", choices=("png", "jpg"), default="png",
                        help="png: keep the original PNG bytes (default); jpg: transcode with cv2 "
                             "(the released model trained on JPEG)")
    parser.add_argument("--jpeg-quality", type=int, default=92, help="JPEG quality for --image-format jpg")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sample-to-shard permutation")
    parser.add_argument("--clip-length", type=int, default=5, help="frames per training window (default 5)")
    parser.add_argument("--verify", choices=("crc", "decode"), default="crc",
                        help="input check: PNG structure + chunk CRCs (default, fast) or a full decode")
    parser.add_argument("--workers", type=int, default=min(4, os.cpu_count() or 1),
                        help="processes for JPEG transcoding")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from mmsf.data.shards.raw_clips import write_raw_shards

    if args.shards < 1:
        raise ValueError(f"--shards must be >= 1, got {args.shards}")
    index = write_raw_shards(
        split_path=args.split, subset=args.subset, root=args.root, out_dir=args.out,
        num_shards=args.shards, image_format=args.image_format, jpeg_quality=args.jpeg_quality,
        seed=args.seed, clip_length=args.clip_length, verify=args.verify, workers=args.workers,
        progress=not args.no_progress,
    )
    total = sum(s["bytes"] for s in index["shards"])
    print(f"shard: {index['num_samples']} samples ({index['num_windows']} windows) in "
          f"{index['num_shards']} shards, {total / 1e6:.1f} MB -> {args.out}")
    return 0
