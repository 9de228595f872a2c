"""What ``mmsf evaluate`` does: a checkpoint on a KITTI 2015-style shard set -> the metrics summary, with
the optional per-image pictures, the HTML tables and the ``predictions.h5`` of the scored estimates.

The metrics are ``mmsf.evaluation.evaluator``'s (devkit counts, EPE, depth errors, temporal consistency,
runtime, diagnostics); this module wires the checkpoint, the data and the outputs around them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import mmsf
from mmsf.evaluation import evaluator, loading
from mmsf.evaluation.metrics import format_table
from mmsf.evaluation.motion import MotionAccumulator
from mmsf.evaluation.report_tables import metrics_html
from mmsf.inference.motion import KITTI_FPS
from mmsf.inference.predictions_h5 import PredictionWriter
from mmsf.utils.io import atomic_write_json, atomic_write_text
from mmsf.wild.camera import is_up_to_scale

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvaluateOptions:
    """The settings of one evaluation (``mmsf evaluate``'s flags): ``height``/``width`` None = the
    checkpoint's; ``pictures`` a folder for the first ``num_pictures`` (None: all) images; ``table`` an
    HTML file; ``runtime_repeats`` 0 skips the timing; ``save_predictions`` an HDF5 file;
    ``diagnostics`` False skips the middle / first time step scores; ``motion`` False skips the
    camera/object motion section (``mmsf.evaluation.motion.MotionAccumulator``)."""

    max_samples: int | None = None
    flip_pp: bool = True
    height: int | None = None
    width: int | None = None
    workers: int = 0
    progress: bool = True
    pictures: str | None = None
    num_pictures: int | None = None
    table: str | None = None
    runtime_repeats: int = 5
    save_predictions: str | None = None
    diagnostics: bool = True
    precision: str = "auto"  # the network's arithmetic: auto | fp32 | bf16 (mmsf.utils.precision)
    motion: bool = True

    def __post_init__(self) -> None:
        if self.num_pictures is not None and self.num_pictures < 0:
            raise ValueError(f"--num-pictures must be >= 0, got {self.num_pictures}")


def _prediction_writer(path: str, *, model, record, hw, options: EvaluateOptions, data: str,
                       index_sha: str) -> PredictionWriter:
    return PredictionWriter(path, attrs={
        "source": "mmsf evaluate",
        "checkpoint": str(record.path.resolve()),
        "checkpoint_sha256": record.sha256,
        "preset": (getattr(model, "spec", None) or {}).get("preset", "unknown"),
        "mmsf_version": mmsf.__version__,
        "network_hw": list(hw),
        "baseline": evaluator.DEPTH_BASELINE_M,  # the depth the rows hold: fx * baseline / d
        "flip_postprocess": options.flip_pp,
        "precision": model.precision,
        "data": str(Path(data).resolve()),
        "data_index_sha256": index_sha,
        "rows": "one per KITTI 2015 image, frame 10 (estimates 10 -> 11) at the GT resolution",
    })


def evaluate_checkpoint(checkpoint: str, data: str, out: str, *, device: torch.device,
                        options: EvaluateOptions) -> dict:
    """Score ``checkpoint`` on the shard set ``data``, write the metrics JSON ``out`` (atomically) and the
    extras ``options`` asks for; returns the summary written."""
    model, record = loading.load_model(checkpoint, device)
    if (problem := loading.describe_non_finite(model, record.path)) is not None:
        # scored all the same: every NaN estimate counts as an outlier (``non_finite_estimates``)
        log.warning("%s; every estimate will be NaN and score as an outlier", problem)
    model = loading.set_precision(model, device, options.precision)
    hw = loading.network_hw(record.extra, height=options.height, width=options.width, checkpoint=record.path)
    held = loading.shard_frames(data)
    diagnostics = options.diagnostics and len(held) > evaluator.CLIP_LENGTH
    batches, index_sha = loading.kitti_batches(
        data, hw=hw, extra=record.extra, workers=options.workers, frames=len(held) if diagnostics else 5
    )
    state = {"runtime": None, "pictures": 0, "intrinsics": []}
    motion = (MotionAccumulator(fps=KITTI_FPS, baseline=evaluator.DEPTH_BASELINE_M,
                                up_to_scale=is_up_to_scale(model)) if options.motion else None)
    writer = None

    def on_batch(batch) -> None:
        if state["runtime"] is None and options.runtime_repeats > 0:
            state["runtime"] = evaluator.measure_step_runtime(
                model, batch, device=device, repeats=options.runtime_repeats
            )

    def on_prediction(batch, b, gt, pred) -> None:
        if motion is not None:  # reads the scored arrays, changes nothing the other metrics see
            motion.add(pred.key, gt=gt, k=batch.gt.k[b].double().cpu().numpy(), depth=pred.depth,
                       sceneflow=pred.sceneflow)
        if writer is not None:
            writer.append(evaluator.prediction_row(pred))
            state["intrinsics"].append(batch.gt.k[b].double().cpu().numpy())
        if options.pictures and (options.num_pictures is None or state["pictures"] < options.num_pictures):
            path = Path(options.pictures) / f"{pred.key}.png"
            evaluator.save_pictures(path, batch=batch, b=b, gt=gt, pred=pred)
            state["pictures"] += 1

    progress = tqdm(desc="evaluate", unit="img", total=options.max_samples, disable=not options.progress)
    try:
        if options.save_predictions:  # inside the try: a signal right after it was created removes it
            writer = _prediction_writer(options.save_predictions, model=model, record=record, hw=hw,
                                        options=options, data=data, index_sha=index_sha)
        acc = evaluator.evaluate_model(
            model, batches, device=device, flip_pp=options.flip_pp, max_samples=options.max_samples,
            diagnostics=diagnostics, on_batch=on_batch, on_prediction=on_prediction, progress=progress,
        )
        if acc.devkit.num_images == 0:
            raise ValueError(f"{data}: no samples evaluated (empty shard set?)")
        if writer is not None:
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
            "data": str(Path(data).resolve()),
            "data_index_sha256": index_sha,
            "config": record.config,
            "model_spec": getattr(model, "spec", None),
            "input_hw": list(hw),
            "flip_postprocess": options.flip_pp,
            "precision": model.precision,
            "runtime": state["runtime"],
            "predictions": (str(Path(options.save_predictions).resolve()) if options.save_predictions
                            else None),
        }
    )
    if motion is not None:
        summary["motion"] = motion.summary()
    atomic_write_json(out, summary)
    if options.table:
        title = f"{Path(checkpoint).parent.name} on {Path(data).name}"
        atomic_write_text(options.table, metrics_html(summary, title=title))
    return summary


def report_text(summary: dict) -> str:
    """The console report of an evaluation summary: the devkit table, one line of EPE / depth / temporal
    errors, the diagnostics."""
    d, tc = summary["depth"], summary["temporal_consistency"]["aepe_m"]
    line = (f"EPE occ {summary['EPE']['occ']:.3f} px | abs rel {d['abs_rel']:.4f} sq rel {d['sq_rel']:.4f} "
            f"rmse {d['rmse']:.3f} m | temporal AEPE {tc if tc is None else round(tc, 4)} m")
    lines = [format_table(summary), line, evaluator.format_diagnostics(summary["diagnostics"])]
    if summary.get("motion"):
        lines.append(format_motion(summary["motion"]))
    return "\n".join(lines)


def format_motion(section: dict) -> str:
    """Two lines of the motion section: the prediction and the "everything static" baseline."""
    def fmt(value, spec: str) -> str:
        return "-" if value is None else format(value, spec)

    out = [f"camera / object motion ({section['num_images']} images, {section['unreliable']} unreliable; "
           f"reference: GT scene flow of background pixels)"]
    for name in ("prediction", "static_baseline"):
        s = section[name]
        out.append(f"  {name:16s} t {fmt(s['translation_m'], '.3f')} m "
                   f"({fmt(s['translation_relative'], '.2f')} rel) | rot {fmt(s['rotation_deg'], '.3f')} "
                   f"deg | "
                   f"mask IoU {fmt(s['mask_iou'], '.3f')} "
                   f"F1 {fmt(s['mask_f1'], '.3f')} | speed err {fmt(s['speed_error_mps'], '.2f')} m/s "
                   f"({s['objects_matched']}/{s['objects']} matched)")
    return "\n".join(out)
