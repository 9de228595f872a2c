"""``mmsf synth``: render the synthetic KITTI world (raw drive archives + a KITTI 2015-layout set)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", required=True, type=Path, help="output folder (raw/, kitti2015/, scenes/, ...)"
    )
    parser.add_argument("--seed", type=int, default=0, help="world seed: same seed, same bytes (default 0)")
    parser.add_argument(
        "--drives", type=int, default=8, help="raw drives in all: train + val + excluded (default 8)"
    )
    parser.add_argument(
        "--frames",
        type=int,
        default=40,
        help="frames per drive (excluded drives get at least 21 + scenes - 1; default 40)",
    )
    parser.add_argument(
        "--kitti2015", type=int, default=40, help="KITTI 2015-style scenes (0 = none; default 40)"
    )
    parser.add_argument(
        "--height", type=int, default=375, help="image height in pixels (default KITTI's 375)"
    )
    parser.add_argument(
        "--width", type=int, default=1242, help="image width in pixels (default KITTI's 1242)"
    )
    parser.add_argument(
        "--threads", type=int, default=2, help="frames rendered at once (same bytes for any count; default 2)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from mmsf.synth.world import SynthConfig, render_world

    cfg = SynthConfig(
        seed=args.seed,
        drives=args.drives,
        frames=args.frames,
        kitti2015=args.kitti2015,
        height=args.height,
        width=args.width,
    )
    plan = render_world(cfg, args.out, progress=not args.no_progress, threads=args.threads)
    print(
        f"synth: {len(plan.drives)} drives ({len(plan.train)} train, {len(plan.val)} val, "
        f"{len(plan.excluded)} excluded), {sum(plan.frames)} stereo frames at {cfg.height}x{cfg.width}, "
        f"{len(plan.kitti_scenes)} KITTI 2015 scenes -> {args.out}"
    )
    return 0
