"""``mmsf synth-wsvd``: render tiny synthetic side-by-side stereo videos, clean or with one injected
defect each (vertical offset, lens distortion, narrow baseline, swapped views, letterbox, blur, burnt-in
text, low resolution, static scene), as the input of ``mmsf curate-wsvd`` where no WSVD video exists."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder: videos/, frames/data/<id>/, clips.json, expected.json")
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    parser.add_argument("--frames", type=int, default=28, help="frames per video (default 28)")
    parser.add_argument("--height", type=int, default=64, help="view height in pixels (default 64)")
    parser.add_argument("--width", type=int, default=96, help="view width in pixels (default 96)")
    parser.add_argument("--clean", type=int, default=2, help="number of clean videos (default 2)")
    parser.add_argument("--defects", default="all",
                        help="comma-separated defects, or 'all' (default); 'clean' adds the clean videos")
    parser.add_argument("--layout", choices=("videos", "frames", "both"), default="both",
                        help="side-by-side videos, frame folders, or both (default)")
    parser.add_argument("--codec", choices=("mp4v", "mjpg", "ffv1"), default="mp4v",
                        help="video codec: mp4v in .mp4 (default), MJPG or lossless FFV1 in .avi")
    parser.add_argument("--calibration", choices=("fixed", "random"), default="fixed",
                        help="fixed: f = 0.9 W, 0.54 m for every video (default); random: each clean video "
                        "gets its own f (0.625-1.875 W) and baseline (0.15-0.30 m), unknown to curation and "
                        "training")
    parser.add_argument("--ground-truth", action="store_true",
                        help="write gt/<id>.npz per clean video: true camera, depth and optical flow of the "
                        "left view on every --gt-step-th frame")
    parser.add_argument("--gt-step", type=int, default=4,
                        help="frame step of the ground truth (default 4, the curation's frame sampling)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from mmsf.synth.stereo_video import DEFECTS, make_synthetic_wsvd

    defects = (DEFECTS if args.defects == "all"
               else tuple(d.strip() for d in args.defects.split(",") if d.strip()))
    record = make_synthetic_wsvd(args.out, seed=args.seed, frames=args.frames, height=args.height,
                                 width=args.width, defects=defects, clean_videos=args.clean,
                                 layout=args.layout, codec=args.codec, progress=not args.no_progress,
                                 calibration=args.calibration, ground_truth=args.ground_truth,
                                 gt_step=args.gt_step)
    print(f"synth-wsvd: {len(record['videos'])} stereo videos of {args.frames} frames at "
          f"2 x {args.width}x{args.height} ({args.layout}, {args.codec}) -> {args.out}")
    return 0
