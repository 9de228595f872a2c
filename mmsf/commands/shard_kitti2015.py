"""``mmsf shard-kitti2015``: KITTI Scene Flow 2015 training scenes (frames 07..11 + all GT) as shards."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--root", required=True, type=Path,
                        help="folder holding data_scene_flow/, data_scene_flow_multiview/ and "
                             "data_scene_flow_calib/ (the extracted archives)")
    parser.add_argument("--ids", choices=("all", "train", "val"), default="all",
                        help="all 200, the 160 fine-tuning ids, or the 40 held-out validation ids")
    parser.add_argument("--num-scenes", type=int, default=200,
                        help="training scenes the set holds "
                             "(KITTI 2015: 200; a smaller synthetic set: its size)")
    parser.add_argument("--out", required=True, type=Path,
                        help="shard set directory (replaced atomically; an existing folder only if it "
                             "holds nothing but an mmsf shard set)")
    parser.add_argument("--shards", type=int, default=8, help="number of tars (default 8)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sample-to-shard permutation")
    parser.add_argument("--diagnostic-frames", action="store_true",
                        help="also store multiview frames 12 and 13, so that `mmsf evaluate` scores the "
                             "10 -> 11 GT from the middle and first time steps too (diagnostics)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from mmsf.data.shards.kitti2015 import write_kitti2015_shards

    if args.shards < 1:
        raise ValueError(f"--shards must be >= 1, got {args.shards}")
    index = write_kitti2015_shards(root=args.root, ids=args.ids, out_dir=args.out, num_shards=args.shards,
                                   seed=args.seed, progress=not args.no_progress,
                                   num_scenes=args.num_scenes, diagnostic_frames=args.diagnostic_frames)
    total = sum(s["bytes"] for s in index["shards"])
    print(f"shard-kitti2015: {index['num_samples']} scenes in {index['num_shards']} shards, "
          f"{total / 1e6:.1f} MB -> {args.out}")
    return 0
