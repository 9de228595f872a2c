"""``mmsf split``: the scene-level train/validation split manifest from committed scene lists."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--train", required=True, type=Path, help="training scene list (one drive per line)")
    parser.add_argument("--val", required=True, type=Path, help="validation scene list")
    parser.add_argument("--exclude", type=Path, default=None,
                        help="drives that must appear in neither list (KITTI: the 29 KITTI 2015 drives)")
    parser.add_argument("--root", required=True, type=Path, help="KITTI raw tree (ROOT/<date>/<drive>/...)")
    parser.add_argument("--out", required=True, type=Path, help="split manifest JSON to write (atomically)")


def run(args: argparse.Namespace) -> int:
    from mmsf.data.formats.splits import make_split, read_scene_list, write_split

    excluded = read_scene_list(args.exclude) if args.exclude is not None else []
    split = make_split(
        train=read_scene_list(args.train),
        val=read_scene_list(args.val),
        excluded=excluded,
        root=args.root,
    )
    write_split(split, args.out)
    train_frames = sum(split.frames[d] for d in split.train)
    val_frames = sum(split.frames[d] for d in split.val)
    print(f"split: {len(split.train)} train drives ({train_frames} frames), {len(split.val)} val drives "
          f"({val_frames} frames), {len(split.excluded)} excluded -> {args.out}")
    return 0
