"""``mmsf evaluate``: a checkpoint on KITTI 2015-style shards -> metrics JSON (+ pictures).

Metrics (all pooled over pixels of all images): the devkit's D1, D2, Fl, SF (bg/fg/all, occ and noc,
with *_result), flow EPE, depth errors (abs rel, sq rel, rmse on valid disp_occ_0; GT depth =
fx * 0.54 / d, no cap, no median scaling), the temporal consistency of the supplementary (see
``mmsf.evaluation.temporal``) and the runtime per time step (median of synchronised runs).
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
    parser.add_argument("--pictures", default=None, help="folder for per-image PNGs (input, maps, errors)")
    parser.add_argument("--runtime-repeats", type=int, default=5, help="timed forward passes (0 = skip)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from mmsf.evaluation import evaluator, session
    from mmsf.evaluation.metrics import format_table
    from mmsf.utils.io import atomic_write_json

    device = session.resolve_device(args.device)
    model, extra = session.load_model(args.checkpoint, device)
    hw = session.network_hw(extra, height=args.height, width=args.width, checkpoint=args.checkpoint)
    batches, index_sha = session.kitti_batches(args.data, hw=hw, extra=extra, workers=args.workers)
    acc = evaluator.EvaluationAccumulator()
    runtime = None
    seen = 0
    progress = tqdm(desc="evaluate", unit="img", total=args.max_samples, disable=args.quiet)
    for batch in batches:
        batch = batch.to(device)
        if runtime is None and args.runtime_repeats > 0:
            runtime = evaluator.measure_step_runtime(
                model, batch, device=device, repeats=args.runtime_repeats
            )
        for b, pred in enumerate(evaluator.predict_batch(model, batch, flip_pp=not args.no_flip_pp)):
            gt = evaluator.frame_gt(batch.gt, b)
            acc.add(gt=gt, pred=pred, fx=float(batch.gt.k[b, 0, 0]))
            if args.pictures:
                evaluator.save_pictures(
                    Path(args.pictures) / f"{pred.key}.png", batch=batch, b=b, gt=gt, pred=pred
                )
            seen += 1
            progress.update(1)
            if args.max_samples is not None and seen >= args.max_samples:
                break
        if args.max_samples is not None and seen >= args.max_samples:
            break
    progress.close()
    if seen == 0:
        raise ValueError(f"{args.data}: no samples evaluated (empty shard set?)")
    summary = acc.summary()
    summary.update(
        {
            "checkpoint": str(Path(args.checkpoint).resolve()),
            "checkpoint_sha256": session.file_sha256(args.checkpoint),
            "data": str(Path(args.data).resolve()),
            "data_index_sha256": index_sha,
            "config": session.model_config_record(extra),
            "model_spec": getattr(model, "spec", None),
            "input_hw": list(hw),
            "flip_postprocess": not args.no_flip_pp,
            "runtime": runtime,
        }
    )
    atomic_write_json(args.out, summary)
    if not args.quiet:
        print(format_table(summary))
        d, tc = summary["depth"], summary["temporal_consistency"]["aepe_m"]
        print(
            f"EPE occ {summary['EPE']['occ']:.3f} px | abs rel {d['abs_rel']:.4f} sq rel {d['sq_rel']:.4f} "
            f"rmse {d['rmse']:.3f} m | temporal AEPE {tc if tc is None else round(tc, 4)} m"
        )
    return 0
