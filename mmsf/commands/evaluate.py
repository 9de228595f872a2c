"""``mmsf evaluate``: a checkpoint on KITTI 2015-style shards -> metrics JSON (+ pictures).

Metrics (all pooled over pixels of all images): the devkit's D1, D2, Fl, SF (bg/fg/all, occ and noc,
with *_result), flow EPE, depth errors (abs rel, sq rel, rmse on valid disp_occ_0; GT depth =
fx * 0.54 / d, no cap, no median scaling), the temporal consistency of the supplementary (see
``mmsf.evaluation.temporal``) and the runtime per time step (median of synchronised runs).
``diagnostics``: the same GT scored from the middle and first time steps of clips 08..12 and 09..13
when the shards hold frames 12 and 13 (see ``mmsf.evaluation.evaluator``).
"""

from __future__ import annotations

import argparse


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags shared with ``export-kitti``."""
    parser.add_argument("--checkpoint", required=True, help="mmsf checkpoint (.ckpt)")
    parser.add_argument("--data", required=True, help="KITTI 2015-style shard set (index.json + tars)")
    parser.add_argument("--max-samples", type=int, default=None, help="stop after N images")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--no-flip-pp", action="store_true", help="skip the flip post-processing")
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


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from mmsf.evaluation import evaluator, model_and_data
    from mmsf.evaluation.metrics import format_table
    from mmsf.utils.device import resolve_device
    from mmsf.utils.io import atomic_write_json

    if args.num_pictures is not None and args.num_pictures < 0:
        raise ValueError(f"--num-pictures must be >= 0, got {args.num_pictures}")
    device = resolve_device(args.device)
    model, record = model_and_data.load_model(args.checkpoint, device)
    hw = model_and_data.network_hw(record.extra, height=args.height, width=args.width, checkpoint=record.path)
    held = model_and_data.shard_frames(args.data)
    diagnostics = not args.no_diagnostics and len(held) > evaluator.CLIP_LENGTH
    batches, index_sha = model_and_data.kitti_batches(
        args.data, hw=hw, extra=record.extra, workers=args.workers, frames=len(held) if diagnostics else 5
    )
    state = {"runtime": None, "pictures": 0, "intrinsics": []}
    writer = None
    if args.save_predictions:
        import mmsf
        from mmsf.evaluation.h5io import PredictionWriter

        writer = PredictionWriter(args.save_predictions, attrs={
            "source": "mmsf evaluate",
            "checkpoint": str(record.path.resolve()),
            "checkpoint_sha256": record.sha256,
            "preset": (getattr(model, "spec", None) or {}).get("preset", "unknown"),
            "mmsf_version": mmsf.__version__,
            "network_hw": list(hw),
            "baseline": 0.54,  # KITTI's, as the evaluation's depth (fx * 0.54 / d)
            "flip_postprocess": not args.no_flip_pp,
            "data": str(Path(args.data).resolve()),
            "data_index_sha256": index_sha,
            "rows": "one per KITTI 2015 image, frame 10 (estimates 10 -> 11) at the GT resolution",
        })

    def on_batch(batch) -> None:
        if state["runtime"] is None and args.runtime_repeats > 0:
            state["runtime"] = evaluator.measure_step_runtime(
                model, batch, device=device, repeats=args.runtime_repeats
            )

    def on_prediction(batch, b, gt, pred) -> None:
        if writer is not None:
            writer.append(evaluator.prediction_row(pred))
            state["intrinsics"].append(batch.gt.k[b].double().cpu().numpy())
        if args.pictures and (args.num_pictures is None or state["pictures"] < args.num_pictures):
            path = Path(args.pictures) / f"{pred.key}.png"
            evaluator.save_pictures(path, batch=batch, b=b, gt=gt, pred=pred)
            state["pictures"] += 1

    progress = tqdm(desc="evaluate", unit="img", total=args.max_samples, disable=args.quiet)
    try:
        acc = evaluator.evaluate_model(
            model, batches, device=device, flip_pp=not args.no_flip_pp, max_samples=args.max_samples,
            diagnostics=diagnostics, on_batch=on_batch, on_prediction=on_prediction, progress=progress,
        )
        if acc.devkit.num_images == 0:
            raise ValueError(f"{args.data}: no samples evaluated (empty shard set?)")
        if writer is not None:
            import numpy as np

            # (N, 3, 3), row order: each image's K at its GT resolution (KITTI scenes differ)
            writer.update_attrs({"intrinsics": np.stack(state["intrinsics"])})
            writer.close()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        progress.close()
    summary = acc.summary()
    summary.update(
        {
            "checkpoint": str(record.path.resolve()),
            "checkpoint_sha256": record.sha256,
            "data": str(Path(args.data).resolve()),
            "data_index_sha256": index_sha,
            "config": record.config,
            "model_spec": getattr(model, "spec", None),
            "input_hw": list(hw),
            "flip_postprocess": not args.no_flip_pp,
            "runtime": state["runtime"],
            "predictions": str(Path(args.save_predictions).resolve()) if args.save_predictions else None,
        }
    )
    atomic_write_json(args.out, summary)
    if args.table:
        from mmsf.utils.io import atomic_write_text
        from mmsf.viz.report_tables import metrics_html

        title = f"{Path(args.checkpoint).parent.name} on {Path(args.data).name}"
        atomic_write_text(args.table, metrics_html(summary, title=title))
    if not args.quiet:
        print(format_table(summary))
        d, tc = summary["depth"], summary["temporal_consistency"]["aepe_m"]
        print(
            f"EPE occ {summary['EPE']['occ']:.3f} px | abs rel {d['abs_rel']:.4f} sq rel {d['sq_rel']:.4f} "
            f"rmse {d['rmse']:.3f} m | temporal AEPE {tc if tc is None else round(tc, 4)} m"
        )
        print(evaluator.format_diagnostics(summary["diagnostics"]))
    return 0
