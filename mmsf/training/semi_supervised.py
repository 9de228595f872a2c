"""Semi-supervised fine-tuning (``mmsf finetune``, paper Sec. 4 / supplementary;
released losses.py, Loss_SceneFlow_SemiSupFinetune_Multi).

Iterations alternate between a KITTI 2015 clip with ground truth (even steps) and a KITTI raw clip
(odd steps). Every step computes the self-supervised loss of its clip (left pass + right-view pass
under no_grad, as in training); KITTI steps add the flip post-processed pass *with* gradients and the
supervised disparity / disparity-at-t+1 / flow terms, balanced three ways by ``finetune_loss``.
Validation (stage 1, the 40 held-out KITTI 2015 ids): the devkit scene flow outlier rate SF-all of the
flip post-processed last time step, pooled over images; ``best`` = min.
The model comes from ``--init``; its schedule starts at step 0 (the released code mistook the
initialisation for a resume and shifted its epoch counters: released main.py's checkpoint restore).
"""

from __future__ import annotations

from pathlib import Path

from torch import nn

from mmsf.data.loading.batch import ClipBatch
from mmsf.data.shards.index import shard_urls
from mmsf.evaluation.evaluator import frame_gt, predict_batch
from mmsf.evaluation.metrics import frame_counts
from mmsf.losses import FinetuneLossConfig, SelfSupLossConfig, finetune_loss
from mmsf.models.checkpoint import load_checkpoint
from mmsf.models.postprocess import blend_flipped, flipped_forward
from mmsf.training.config import FinetuneConfig
from mmsf.training.distributed import DistInfo
from mmsf.training.fit import as_float32, autocast, fit, place_model, prepare_out_dir, resolve_flags, start
from mmsf.training.self_supervised import SelfSupStep, mean_over_clips
from mmsf.training.streams import DataStream

SF_METRICS = ("D1", "D2", "Fl", "SF")


class FinetuneStep(SelfSupStep):
    """Self-supervised loss of the clip, plus the supervised terms when the clip has ground truth."""

    def __init__(
        self,
        model: nn.Module,
        *,
        loss_config: SelfSupLossConfig,
        finetune_config: FinetuneLossConfig,
        amp: bool,
    ):
        super().__init__(model, loss_config=loss_config, amp=amp)
        self.finetune_config = finetune_config

    def forward(self, batch: ClipBatch, detach_disparity: bool = False):
        selfsup_total, selfsup_parts, output = self.selfsup(batch, detach_disparity=detach_disparity)
        output_pp = None
        if batch.gt is not None:
            # = flip_postprocess(model, left, k_left), reusing the left pass: 3 network passes per step as
            # released. Raw clips (no GT) skip the flipped pass: it only enters the supervised terms.
            with autocast(batch.left.device, self.amp):
                flipped = as_float32(flipped_forward(self.model, batch.left, batch.k_left))
            output_pp = output.zip_map(flipped, blend_flipped, blend_flipped)
        total, parts = finetune_loss(
            selfsup_total=selfsup_total, output_pp=output_pp, gt=batch.gt, config=self.finetune_config
        )
        parts = {**{f"selfsup_{k}": v for k, v in selfsup_parts.items() if k != "total"}, **parts}
        return total, parts, output


def sf_validation_sums(model: nn.Module, batch: ClipBatch) -> dict:
    """name -> (100 x outlier pixels, GT pixels) of D1, D2, Fl, SF (all regions, occ GT) for one batch.

    The prediction is the evaluation's (mmsf.evaluation.evaluator): flip post-processed, last time step,
    at GT resolution, in float32 even when training runs under bf16 autocast.
    """
    sums = {name: [0, 0] for name in SF_METRICS}
    for index, prediction in enumerate(predict_batch(model, batch, flip_pp=True)):
        counts = frame_counts(gt=frame_gt(batch.gt, index), estimate=prediction.estimate())
        for name in SF_METRICS:
            errors, pixels = counts["occ"][name][2, :2]  # row "all", columns errors / pixels
            sums[name][0] += int(errors)
            sums[name][1] += int(pixels)
    return {name: (100.0 * errors, pixels) for name, (errors, pixels) in sums.items()}  # percent


def finetune(
    *,
    config: FinetuneConfig,
    init: Path,
    out_dir: Path,
    kitti_shards: Path,
    raw_shards: Path,
    val_shards: Path | None,
    info: DistInfo,
    resume: bool = False,
    max_steps: int | None = None,
) -> Path:
    """Fine-tune the model of ``init`` into ``out_dir``; returns the path of ``final.ckpt``."""
    prepare_out_dir(out_dir, resume=resume, info=info)
    amp, channels_last = resolve_flags(config.run, info.device)
    # Even steps draw KITTI 2015, odd steps raw clips (released CustomBatchSampler_Multi).
    streams = [
        DataStream(
            name="kitti", urls=shard_urls(kitti_shards), config=config.kitti_data, show_progress=info.is_main
        ),
        DataStream(
            name="raw", urls=shard_urls(raw_shards), config=config.raw_data, show_progress=info.is_main
        ),
    ]
    model = place_model(load_checkpoint(init, map_location="cpu"), info.device, channels_last=channels_last)
    step_module = FinetuneStep(model, loss_config=config.loss, finetune_config=config.finetune_loss, amp=amp)

    validate = None
    if val_shards is not None:
        if config.val_data is None:
            raise ValueError("--val-shards was given but the experiment config has val_data: null")
        val_urls = shard_urls(val_shards)

        def validate() -> dict[str, float]:
            return mean_over_clips(
                val_urls,
                config.val_data,
                lambda batch: sf_validation_sums(model, batch),
                max_clips=config.run.val_clips,
                info=info,
            )

    return fit(start(out_dir=out_dir, info=info, model=model, step_module=step_module, streams=streams,
                     validate=validate, val_key="SF", config=config, resume=resume, max_steps=max_steps))
