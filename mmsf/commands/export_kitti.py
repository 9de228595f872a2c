"""``mmsf export-kitti``: a KITTI 2015 scene flow benchmark submission from a checkpoint.

Writes ``OUT/disp_0``, ``OUT/disp_1``, ``OUT/flow`` with ``%06d_10.png`` at the original image size
(16-bit; values clipped before the cast, never wrapped as the released exporter did; disparity >= 1/256
px where valid), named by the KITTI id of each sample (keys ``kitti2015-%06d``). The prediction is the
same as ``mmsf evaluate``'s, so ``mmsf kitti-eval`` on the export reproduces its devkit numbers up to
the 1/256 px (disparity) and 1/64 px (flow) quantisation.

A checkpoint with non-finite weights is refused before anything is written (its submission would be all
missing pixels, which the devkit fills by interpolation and scores better than a trained network), and
so is an image whose disparity or flow estimate has no finite value (the images before it are kept, but
``export.json``, written last, is not). Fewer non-finite pixels are written as missing, with a warning
and their count in ``export.json``.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mmsf.commands.evaluate import add_model_arguments

    add_model_arguments(parser)
    parser.add_argument("--out", required=True, help="submission folder (disp_0/, disp_1/, flow/)")


def run(args: argparse.Namespace) -> int:
    from mmsf.utils.signals import sigterm_raises

    with sigterm_raises():  # a terminated export removes the PNG it was writing, like an interrupted one
        return _export(args)


def _export(args: argparse.Namespace) -> int:
    import json
    import logging
    from pathlib import Path

    import numpy as np
    from tqdm import tqdm

    from mmsf.evaluation import evaluator, loading
    from mmsf.evaluation.export import write_frame_estimate
    from mmsf.utils.device import resolve_device
    from mmsf.utils.io import atomic_write_json

    device = resolve_device(args.device)
    model, record = loading.load_model(args.checkpoint, device)
    loading.require_finite_weights(model, record.path, command="export-kitti")
    model = loading.set_precision(model, device, args.precision)
    hw = loading.network_hw(record.extra, height=args.height, width=args.width, checkpoint=record.path)
    batches, index_sha = loading.kitti_batches(args.data, hw=hw, extra=record.extra,
                                               workers=args.workers)
    out = Path(args.out)
    written: list[int] = []
    missing = {"disp_0": 0, "disp_1": 0, "flow": 0}
    pixels = 0
    progress = tqdm(desc="export-kitti", unit="img", total=args.max_samples, disable=args.quiet)
    for batch in batches:
        for pred in evaluator.predict_batch(model, batch.to(device), flip_pp=not args.no_flip_pp):
            idx = evaluator.kitti_id(pred.key)
            if idx in written:
                raise ValueError(f"{args.data}: KITTI id {idx} appears twice")
            estimate = pred.estimate()
            masks = {"disp_0": estimate.disp_0_valid, "disp_1": estimate.disp_1_valid,
                     "flow": estimate.flow_valid}
            empty = [name for name, valid in masks.items() if not valid.any()]
            if empty:
                raise ValueError(f"{args.checkpoint}: KITTI id {idx:06d}: the {', '.join(empty)} estimate "
                                 f"has no finite value; refusing to export an empty submission "
                                 f"({len(written)} earlier image(s) written to {out}, no export.json)")
            for name, valid in masks.items():
                missing[name] += int(valid.size - np.count_nonzero(valid))
            pixels += estimate.disp_0.size
            write_frame_estimate(out, idx, estimate)
            written.append(idx)
            progress.update(1)
            if args.max_samples is not None and len(written) >= args.max_samples:
                break
        if args.max_samples is not None and len(written) >= args.max_samples:
            break
    progress.close()
    if not written:
        raise ValueError(f"{args.data}: no samples exported (empty shard set?)")
    if any(missing.values()):
        logging.getLogger("mmsf.export_kitti").warning(
            "%s: non-finite estimates written as missing pixels (of %d): %s; the devkit fills them by "
            "interpolation", out, pixels, ", ".join(f"{k} {v}" for k, v in missing.items()))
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
            "non_finite_pixels": missing,
            "precision": model.precision,
            "model_spec": json.loads(json.dumps(getattr(model, "spec", None))),
        },
    )
    if not args.quiet:
        print(f"wrote {len(written)} images to {out}/{{disp_0,disp_1,flow}}")
    return 0
