"""``mmsf evaluate``: a checkpoint on KITTI 2015-style shards -> metrics JSON (+ pictures).

Metrics (all pooled over pixels of all images): the devkit's D1, D2, Fl, SF (bg/fg/all, occ and noc,
with *_result), flow EPE, depth errors (abs rel, sq rel, rmse on valid disp_occ_0; GT depth =
fx * 0.54 / d, no cap, no median scaling), the temporal consistency of the supplementary (see
``mmsf.evaluation.temporal``) and the runtime per time step (median of synchronised runs).
``diagnostics``: the same GT scored from the middle and first time steps of clips 08..12 and 09..13
when the shards hold frames 12 and 13 (see ``mmsf.evaluation.evaluator``).
``motion``: the camera/object motion split of the prediction scored against the camera motion fitted
to the GT scene flow of background pixels and the moving ``obj_map`` objects, next to "everything
static" (see ``mmsf.evaluation.motion``; ``--no-motion`` leaves it out).
"""

from __future__ import annotations

import argparse

from mmsf.commands.arg_types import positive_int


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags shared with ``export-kitti``."""
    parser.add_argument("--checkpoint", required=True, help="mmsf checkpoint (.ckpt)")
    parser.add_argument("--data", required=True, help="KITTI 2015-style shard set (index.json + tars)")
    parser.add_argument("--max-samples", type=positive_int, default=None, help="stop after N images")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--no-flip-pp", action="store_true", help="skip the flip post-processing")
    parser.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"),
                        help="network arithmetic: bf16 autocast or fp32; auto (default): bf16 on CUDA and on "
                             "CPUs with native bf16 (avx512_bf16 / amx_bf16), else fp32")
    parser.add_argument("--height", type=int, default=None, help="input height (default: from checkpoint)")
    parser.add_argument("--width", type=int, default=None, help="input width (default: from checkpoint)")
    parser.add_argument("--workers", type=int, default=0, help="loader worker processes")
    parser.add_argument("--quiet", action="store_true", help="no progress bar and no table")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser)
    parser.add_argument("--out", required=True, help="metrics JSON to write (atomically)")
    parser.add_argument("--pictures", default=None,
                        help="folder for per-image PNGs (input, maps, KITTI devkit error maps)")
    parser.add_argument("--num-pictures", type=int, default=None,
                        help="write pictures of the first N images only (default: all)")
    parser.add_argument("--table", default=None, metavar="F.html",
                        help="also write the metrics as an HTML page (tables of the devkit metrics, depth, "
                             "diagnostics)")
    parser.add_argument("--runtime-repeats", type=int, default=5, help="timed forward passes (0 = skip)")
    parser.add_argument("--save-predictions", default=None, metavar="F.h5",
                        help="write the full-precision estimates that were scored (disparity, "
                             "disparity_next, depth, sceneflow, optical_flow at GT resolution, kitti_id) "
                             "to this HDF5 file; "
                             "`mmsf kitti-eval --pred F.h5` scores it")
    parser.add_argument("--no-diagnostics", action="store_true",
                        help="skip the middle / first time step diagnostics (shards with frames 07..13)")
    parser.add_argument("--no-motion", action="store_true",
                        help="skip the camera/object motion section of the metrics (camera-motion errors, "
                             "moving-mask IoU/F1, object speed errors, each next to 'everything static')")


def run(args: argparse.Namespace) -> int:
    from mmsf.evaluation.run import EvaluateOptions, evaluate_checkpoint, report_text
    from mmsf.utils.device import resolve_device
    from mmsf.utils.signals import sigterm_raises

    options = EvaluateOptions(
        max_samples=args.max_samples, flip_pp=not args.no_flip_pp, height=args.height, width=args.width,
        workers=args.workers, progress=not args.quiet, pictures=args.pictures, num_pictures=args.num_pictures,
        table=args.table, runtime_repeats=args.runtime_repeats, save_predictions=args.save_predictions,
        diagnostics=not args.no_diagnostics, precision=args.precision, motion=not args.no_motion,
    )
    device = resolve_device(args.device)
    with sigterm_raises():  # a terminated run removes its temporary files like an interrupted one
        summary = evaluate_checkpoint(args.checkpoint, args.data, args.out, device=device, options=options)
    if not args.quiet:
        print(report_text(summary))
    return 0
