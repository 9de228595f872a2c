"""``mmsf kitti-eval``: the KITTI devkit scene flow metric on any method's KITTI-format PNGs.

Both the ``occ`` (all pixels, what the leaderboard ranks) and ``noc`` GT are always scored, with and
without the devkit background interpolation (``*_result``); see ``mmsf.evaluation.metrics``.

Density (the share of GT pixels with an estimate) is always reported. The devkit fills missing pixels by
background interpolation, so an empty submission (density 0 % for disparity, disparity at t+1 or flow,
e.g. one exported from a network with NaN weights) scores plausible numbers; it is an error unless
``--allow-empty`` (then ``"empty_submission": true`` in the JSON and a warning). A density below 100 % is
a warning.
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
    parser.add_argument("--allow-empty", action="store_true",
                        help="score a submission with no valid estimate (density 0 %%) instead of refusing "
                             "it; the JSON then says empty_submission: true")
    parser.add_argument("--quiet", action="store_true", help="no progress bar and no table")

# the density of each map the devkit reads (``density_per_metric["occ"]`` in the summary)
_MAP_DENSITY = {"disp_0": "D1", "disp_1": "D2", "flow": "Fl"}


def run(args: argparse.Namespace) -> int:
    import logging
    from pathlib import Path

    from mmsf.evaluation.export import evaluate_folders
    from mmsf.evaluation.metrics import format_table
    from mmsf.utils.io import atomic_write_json

    log = logging.getLogger("mmsf.kitti_eval")
    summary = evaluate_folders(args.gt, args.pred, progress=not args.quiet, ids=args.ids)
    densities = {name: summary["density_per_metric"]["occ"][metric] for name, metric in _MAP_DENSITY.items()}
    listing = ", ".join(f"{name} {value:.2f} %" for name, value in densities.items())
    empty = [name for name, value in densities.items() if value == 0.0]
    summary["empty_submission"] = bool(empty)
    if empty and not args.allow_empty:
        raise ValueError(f"{args.pred}: the submission has no valid estimate in {', '.join(empty)} (density "
                         f"{listing}); the devkit would score the interpolation of nothing. Refusing to "
                         f"score it (--allow-empty scores it anyway)")
    if empty:
        log.warning("%s: empty submission (density %s) scored because of --allow-empty", args.pred, listing)
    elif min(densities.values()) < 100.0:
        log.warning("%s: density %s: the missing pixels are filled by background interpolation", args.pred,
                    listing)
    summary["ids"] = args.ids
    summary["gt"] = str(Path(args.gt).resolve())
    summary["pred"] = str(Path(args.pred).resolve())
    atomic_write_json(args.out, summary)
    if not args.quiet:
        print(format_table(summary))
    return 0
