"""``mmsf export-kitti``: a KITTI 2015 scene flow benchmark submission from a checkpoint.

Writes ``OUT/disp_0``, ``OUT/disp_1``, ``OUT/flow`` with ``%06d_10.png`` at the original image size
(16-bit; values clipped before the cast, never wrapped as the released exporter did; disparity >= 1/256
px where valid), named by the KITTI id of each sample (keys ``kitti2015-%06d``). The prediction is the
same as ``mmsf evaluate``'s, so ``mmsf kitti-eval`` on the export reproduces its devkit numbers up to
the 1/256 px (disparity) and 1/64 px (flow) quantisation.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mmsf.commands.evaluate import add_model_arguments

    add_model_arguments(parser)
    parser.add_argument("--out", required=True, help="submission folder (disp_0/, disp_1/, flow/)")


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from tqdm import tqdm

    from mmsf.evaluation import evaluator, loading
    from mmsf.evaluation.export import write_frame_estimate
    from mmsf.utils.device import resolve_device
    from mmsf.utils.io import atomic_write_json

    device = resolve_device(args.device)
    model, record = loading.load_model(args.checkpoint, device)
    hw = loading.network_hw(record.extra, height=args.height, width=args.width, checkpoint=record.path)
    batches, index_sha = loading.kitti_batches(args.data, hw=hw, extra=record.extra,
                                               workers=args.workers)
    out = Path(args.out)
    written: list[int] = []
    progress = tqdm(desc="export-kitti", unit="img", total=args.max_samples, disable=args.quiet)
    for batch in batches:
        for pred in evaluator.predict_batch(model, batch.to(device), flip_pp=not args.no_flip_pp):
            idx = evaluator.kitti_id(pred.key)
            if idx in written:
                raise ValueError(f"{args.data}: KITTI id {idx} appears twice")
            write_frame_estimate(out, idx, pred.estimate())
            written.append(idx)
            progress.update(1)
            if args.max_samples is not None and len(written) >= args.max_samples:
                break
        if args.max_samples is not None and len(written) >= args.max_samples:
            break
    progress.close()
    if not written:
        raise ValueError(f"{args.data}: no samples exported (empty shard set?)")
    # provenance next to (not inside) the three benchmark folders; the zip for the server holds only those
    atomic_write_json(
        out / "export.json",
        {
            "checkpoint": str(record.path.resolve()),
            "checkpoint_sha256": record.sha256,
            "data_index_sha256": index_sha,
            "kitti_ids": sorted(written),
            "input_hw": list(hw),
            "flip_postprocess": not args.no_flip_pp,
            "model_spec": json.loads(json.dumps(getattr(model, "spec", None))),
        },
    )
    if not args.quiet:
        print(f"wrote {len(written)} images to {out}/{{disp_0,disp_1,flow}}")
    return 0
