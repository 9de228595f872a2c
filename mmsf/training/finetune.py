"""Semi-supervised fine-tuning (``mmsf finetune``, paper Sec. 4 / supplementary; facts 3.3, 4.6).

Iterations alternate between a KITTI 2015 clip with ground truth (even steps) and a KITTI raw clip
(odd steps). Every step computes the self-supervised loss of its clip (left pass + right-view pass
under no_grad, as in training); KITTI steps add the flip post-processed pass *with* gradients and the
supervised disparity / disparity-at-t+1 / flow terms, balanced three ways by ``finetune_loss``.
Validation (stage 1, the 40 held-out KITTI 2015 ids): the devkit scene flow outlier rate SF-all of the
flip post-processed last time step, pooled over images; ``best`` = min.
The model comes from ``--init``; its schedule starts at step 0 (the released code mistook the
initialisation for a resume and shifted its epoch counters, facts 7.2 #14).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mmsf.data.loader import ClipBatch
from mmsf.data.shards import shard_urls
from mmsf.evaluation.metrics import FrameEstimate, FrameGT, frame_counts
from mmsf.geometry import disp_to_depth, disparity_next, sceneflow_to_flow
from mmsf.losses import FinetuneLossConfig, SelfSupLossConfig, finetune_loss
from mmsf.models.checkpoint import load_checkpoint
from mmsf.models.postprocess import flip_postprocess
from mmsf.training.config import FinetuneConfig
from mmsf.training.distributed import DistInfo
from mmsf.training.fit import as_float32, autocast, fit, prepare_out_dir, resolve_flags, start
from mmsf.training.loop import SelfSupStep, mean_over_clips
from mmsf.training.streams import DataStream

log = logging.getLogger(__name__)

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
            # Raw clips (no GT) skip this pass: its output only enters the supervised terms.
            with autocast(batch.left.device, self.amp):
                output_pp = as_float32(flip_postprocess(self.model, batch.left, batch.k_left))
        total, parts = finetune_loss(
            selfsup_total=selfsup_total, output_pp=output_pp, gt=batch.gt, config=self.finetune_config
        )
        parts = {**{f"selfsup_{k}": v for k, v in selfsup_parts.items() if k != "total"}, **parts}
        return total, parts, output


def frame_estimate(output_pp, gt, index: int, baseline: float) -> FrameEstimate:
    """Dense estimate of sample ``index`` at GT resolution from the last time step (facts 5.1)."""
    hg, wg = gt.disp_occ_0.shape[-2:]
    disparity = output_pp.disparity[0][index : index + 1, -1]  # (1, 1, h, w) fraction of width
    sceneflow = output_pp.sceneflow_forward[0][index : index + 1, -1]  # (1, 3, h, w) m
    disp_px = F.interpolate(disparity, size=(hg, wg), mode="bilinear", align_corners=True) * wg
    sf = F.interpolate(sceneflow, size=(hg, wg), mode="bilinear", align_corners=True)
    k = gt.k[index : index + 1].to(disp_px.dtype)
    fx = k[:, 0, 0]
    disp_1 = disparity_next(disp_px, sf[:, 2:3], fx, baseline)
    flow = sceneflow_to_flow(sf, disp_to_depth(disp_px, fx, baseline), k)
    d0, d1 = disp_px[0, 0].cpu().numpy(), disp_1[0, 0].cpu().numpy()
    all_valid = np.ones((hg, wg), dtype=bool)
    return FrameEstimate(
        disp_0=d0,
        disp_0_valid=all_valid,
        disp_1=d1,
        disp_1_valid=all_valid,
        flow=flow[0].permute(1, 2, 0).cpu().numpy(),
        flow_valid=all_valid,
    )


def frame_gt(gt, index: int) -> FrameGT:
    """Sample ``index`` of a batched ``KittiGT`` as the metric's numpy ``FrameGT``."""
    fields = {}
    for name in FrameGT.__dataclass_fields__:
        value = getattr(gt, name)[index].cpu()
        fields[name] = value.permute(1, 2, 0).numpy() if value.shape[0] == 2 else value[0].numpy()
    return FrameGT(**fields)


def sf_validation_sums(model: nn.Module, batch: ClipBatch, *, amp: bool, baseline: float) -> dict:
    """name -> (outlier pixels, GT pixels) of D1, D2, Fl, SF (all regions, occ GT) for one batch."""
    if batch.gt is None:
        raise ValueError(f"fine-tune validation clips need KITTI 2015 ground truth (clips {batch.keys})")
    with autocast(batch.left.device, amp):
        output_pp = as_float32(flip_postprocess(model, batch.left, batch.k_left))
    sums = {name: [0, 0] for name in SF_METRICS}
    for index in range(batch.left.shape[0]):
        counts = frame_counts(
            gt=frame_gt(batch.gt, index), estimate=frame_estimate(output_pp, batch.gt, index, baseline)
        )
        for name in SF_METRICS:
            errors, pixels = counts["occ"][name][2, :2]  # row "all", columns errors / pixels
            sums[name][0] += int(errors)
            sums[name][1] += int(pixels)
    # percent, as the benchmark reports it
    return {name: (100.0 * errors, pixels) for name, (errors, pixels) in sums.items()}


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
    prepare_out_dir(out_dir, resume=resume, config=config, info=info)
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
    model = load_checkpoint(init, map_location="cpu")
    model = model.to(
        info.device, memory_format=torch.channels_last if channels_last else torch.preserve_format
    )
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
                lambda batch: sf_validation_sums(
                    model, batch, amp=amp, baseline=config.finetune_loss.baseline
                ),
                max_clips=config.run.val_clips,
                info=info,
            )

    run = start(
        out_dir=out_dir,
        info=info,
        model=model,
        step_module=step_module,
        optimizer_config=config.optimizer,
        schedule=config.schedule,
        streams=streams,
        validate=validate,
        val_key="SF",
        run_config=config.run,
        detach_steps=config.detach_steps,
        config=config,
        resume=resume,
        max_steps=max_steps,
    )
    return fit(run)
