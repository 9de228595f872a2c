"""``mmsf make-baseline``: the untrained network or the constant predictor as a checkpoint."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--kind", required=True, choices=("untrained", "constant"),
                        help="untrained: initial weights of --preset; "
                             "constant: median GT disparity, zero flow")
    parser.add_argument("--out", required=True, type=Path, help="checkpoint to write (atomically)")
    parser.add_argument("--height", required=True, type=int, help="network input height it is evaluated at")
    parser.add_argument("--width", required=True, type=int, help="network input width")
    parser.add_argument("--preset", default="mmsf", help="model preset of the untrained network")
    parser.add_argument("--seed", type=int, default=0, help="seed of the untrained weights")
    parser.add_argument("--kitti-shards", type=Path,
                        help="KITTI 2015-style shard set whose median disparity the constant baseline uses")


def run(args: argparse.Namespace) -> int:
    from mmsf.evaluation.baselines import make_baseline

    info = make_baseline(kind=args.kind, out=args.out, height=args.height, width=args.width,
                         preset=args.preset, seed=args.seed, kitti_shards=args.kitti_shards)
    print(f"make-baseline: {info} -> {args.out}")
    return 0
