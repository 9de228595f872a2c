"""``mmsf evaluate-wild``: checkpoints on stereo videos of unknown calibration with ground truth ->
metrics JSON: scale-invariant depth errors (median scale recovered per video) and Fl
(``mmsf.evaluation.wild``)."""

from __future__ import annotations

import argparse
from pathlib import Path


def _named(value: str) -> tuple[str, Path]:
    name, sep, path = value.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"--checkpoint {value!r}: expected NAME=PATH")
    return name, Path(path)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint",
        required=True,
        action="append",
        type=_named,
        metavar="NAME=PATH",
        help="a model to evaluate under NAME (repeat for each model)",
    )
    parser.add_argument(
        "--videos",
        required=True,
        type=Path,
        help="folder of side-by-side stereo videos <id>.mp4 (left half = left view)",
    )
    parser.add_argument(
        "--gt",
        required=True,
        type=Path,
        help="folder of ground-truth files <id>.npz (mmsf synth-wsvd --ground-truth)",
    )
    parser.add_argument("--out", required=True, type=Path, help="metrics JSON to write (atomically)")
    parser.add_argument(
        "--height", type=int, default=None, help="network input height (default: checkpoint's)"
    )
    parser.add_argument("--width", type=int, default=None, help="network input width (default: checkpoint's)")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--no-flip-pp", action="store_true", help="skip the flip post-processing")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default: torch's choice); on a busy CPU, use 1",
    )
    parser.add_argument(
        "--infer-camera",
        action="append",
        default=[],
        metavar="NAME",
        help="give model NAME the camera `mmsf infer` assumes without intrinsics (f = 0.58 W, KITTI's) "
        "instead of its convention camera (the curated videos' 700 px unless it has its own; repeatable)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar and no table")


def run(args: argparse.Namespace) -> int:
    from mmsf.evaluation.wild import evaluate_wild, format_table
    from mmsf.utils.device import resolve_device
    from mmsf.utils.io import atomic_write_json

    names = [n for n, _ in args.checkpoint]
    if len(set(names)) != len(names):
        raise ValueError(f"--checkpoint: duplicate model names in {names}")
    if (args.height is None) != (args.width is None):
        raise ValueError("give both --height and --width, or neither")
    hw = None if args.height is None else (args.height, args.width)
    if args.threads is not None:
        if args.threads <= 0:
            raise ValueError(f"--threads must be positive, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    record = evaluate_wild(
        checkpoints=dict(args.checkpoint),
        videos=args.videos,
        gt_dir=args.gt,
        device=resolve_device(args.device),
        hw=hw,
        flip_pp=not args.no_flip_pp,
        progress=not args.quiet,
        infer_camera=tuple(args.infer_camera),
    )
    atomic_write_json(args.out, record)
    if not args.quiet:
        print(format_table(record))
        models, videos = len(record["models"]), len(record["videos"])
        print(f"evaluate-wild: {models} model(s) on {videos} video(s) -> {args.out}")
    return 0
