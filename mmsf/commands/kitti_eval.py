"""``mmsf kitti-eval``: the KITTI devkit scene flow metric on any method's KITTI-format PNGs.

Both the ``occ`` (all pixels, what the leaderboard ranks) and ``noc`` GT are always scored, with and
without the devkit background interpolation (``*_result``); see ``mmsf.evaluation.metrics``.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--gt", required=True, help="KITTI 2015 training folder (disp_occ_0, ..., obj_map)")
    parser.add_argument("--pred", required=True,
                        help="folder with disp_0/, disp_1/, flow/ (%%06d_10.png), or the .h5 file of "
                             "mmsf evaluate --save-predictions (full precision)")
    parser.add_argument("--out", required=True, help="metrics JSON to write (atomically)")
    parser.add_argument("--ids", choices=("all", "train", "val"), default="all",
                        help="score every GT image (all: the devkit's rule) or only the train / val ids")
    parser.add_argument("--quiet", action="store_true", help="no progress bar and no table")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mmsf.evaluation.export import evaluate_folders
    from mmsf.evaluation.metrics import format_table
    from mmsf.utils.io import atomic_write_json

    summary = evaluate_folders(args.gt, args.pred, progress=not args.quiet, ids=args.ids)
    summary["ids"] = args.ids
    summary["gt"] = str(Path(args.gt).resolve())
    summary["pred"] = str(Path(args.pred).resolve())
    atomic_write_json(args.out, summary)
    if not args.quiet:
        print(format_table(summary))
    return 0
