"""Self-supervised training (``mmsf train``): build data, model, optimizer, then ``fit()``.

One step (released models/model_monosceneflow.py, MonoSceneFlow.forward; losses.py,
Loss_SceneFlow_SelfSup_Multi): the model runs on the left clip; the right clip runs horizontally flipped
through the same network under no_grad and gives the right-view disparity (used only for the stereo
occlusion mask); ``selfsup_loss``; backward; Adam; the per-iteration MultiStep schedule.
Validation: the mean self-supervised loss over the validation drives; ``best`` = min.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from mmsf.config import to_dict
from mmsf.data.loading.batch import ClipBatch
from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import make_loader
from mmsf.data.shards.index import shard_urls
from mmsf.losses import SelfSupLossConfig, selfsup_loss
from mmsf.losses.selfsup import disparity_frames, disparity_scale_search
from mmsf.models import build_model
from mmsf.models.postprocess import flipped_forward
from mmsf.training.config import ExperimentConfig
from mmsf.training.distributed import DistInfo, all_gather_objects
from mmsf.training.fit import (
    CHECKPOINTS,
    as_float32,
    autocast,
    fit,
    init_weights,
    place_model,
    prepare_out_dir,
    resolve_flags,
    start,
)
from mmsf.training.learning_curve import LearningCurve
from mmsf.training.run_checkpoints import resume_candidates
from mmsf.training.streams import DataStream
from mmsf.wild.camera import is_up_to_scale, with_convention_camera
from mmsf.wild.logit_calibration import logit_statistics, set_normalization
from mmsf.wild.pseudo_disparity import fit_batch_scale

log = logging.getLogger(__name__)


class SelfSupStep(nn.Module):
    """The network passes and the loss of one clip, in one module so that DDP sees one forward per step."""

    def __init__(self, model: nn.Module, *, loss_config: SelfSupLossConfig, amp: bool):
        super().__init__()
        self.model, self.loss_config, self.amp = model, loss_config, amp

    def selfsup(self, batch: ClipBatch, *, detach_disparity: bool):
        """-> (total, parts, SceneFlowOutput of the left clip in float32)."""
        batch = with_convention_camera(self.model, batch)  # a no-op but for models trained in the wild
        with autocast(batch.left.device, self.amp):
            output = self.model(batch.left, batch.k_left)
            with torch.no_grad():
                right = flipped_forward(self.model, batch.right, batch.k_right)
        output = as_float32(output)
        disparity_right = [d.float() for d in right.disparity]
        fit = self.disparity_scale(batch, output, disparity_right) if self.loss_config.disparity_fit else None
        total, parts = selfsup_loss(
            left=batch.left,
            right=batch.right,
            k_left=batch.k_left,
            output=output,
            disparity_right=disparity_right,
            baseline=batch.baseline,
            detach_disparity=detach_disparity,
            config=self.loss_config,
            disparity_scale=None if fit is None else (fit.a, fit.b),
        )
        if fit is not None:  # share of stereo pairs whose fit fell back (mmsf.wild.scale_fit)
            parts["fit_fallback"] = fit.fallback.float().mean()
        return total, parts, output

    def disparity_scale(self, batch: ClipBatch, output, disparity_right):
        """Training in the wild (``loss.disparity_fit``): the ``DisparityFit`` (a, b per stereo pair of the
        disparity term) against the pseudo disparity (mmsf.wild.pseudo_disparity), or, with
        ``disparity_fit_mode: search``, the disparity term's own optimum along the scale
        (``disparity_scale_search``)."""
        if self.loss_config.disparity_fit_mode == "search":
            return disparity_scale_search(left=batch.left, right=batch.right, output=output,
                                          disparity_right=disparity_right, config=self.loss_config)
        frames = disparity_frames(batch.left.shape[1], output)
        disparity = output.disparity[0]
        if output.disparity_next is not None:
            disparity = torch.cat([disparity, output.disparity_next[0]], dim=1)
        n = batch.left.shape[0] * len(frames)
        with autocast(batch.left.device, self.amp):
            fit = fit_batch_scale(
                self.model, left=batch.left[:, frames].reshape(n, *batch.left.shape[2:]),
                right=batch.right[:, frames].reshape(n, *batch.right.shape[2:]),
                k=batch.k_left.repeat_interleave(len(frames), dim=0),
                disparity=disparity.reshape(n, *disparity.shape[2:]),
                min_pixels=self.loss_config.fit_min_pixels,
                pseudo_disparity=self.loss_config.pseudo_disparity, mode=self.loss_config.disparity_fit_mode)
        return fit

    def forward(self, batch: ClipBatch, detach_disparity: bool = False):
        return self.selfsup(batch, detach_disparity=detach_disparity)


def mean_over_clips(
    urls: list[str],
    loader_config: LoaderConfig,
    clip_sums: Callable[[ClipBatch], dict],
    *,
    max_clips: int | None,
    info: DistInfo,
) -> dict[str, float]:
    """Sum ``clip_sums(batch)`` (name -> (sum, count)) over this rank's validation clips and all ranks."""
    sums: dict[str, float] = {}
    clips = 0
    with torch.no_grad():
        for batch in make_loader(urls, loader_config):
            if max_clips is not None and clips >= max_clips:
                break
            for name, (value, count) in clip_sums(batch.to(info.device).normalised()).items():
                sums[name] = sums.get(name, 0.0) + float(value)
                sums[f"{name}/count"] = sums.get(f"{name}/count", 0.0) + float(count)
            clips += 1
    # Gathered rather than all-reduced: a rank whose shards held no validation clip has no keys at all.
    merged: dict[str, float] = {}
    for rank_sums in all_gather_objects(sums, info=info):
        for name, value in rank_sums.items():
            merged[name] = merged.get(name, 0.0) + value
    sums = merged
    names = [k for k in sums if not k.endswith("/count")]
    if not names:
        raise RuntimeError(f"validation yielded no clips (shards: {urls[0]} ...)")
    return {name: sums[name] / max(sums[f"{name}/count"], 1.0) for name in names}


def train(
    *,
    config: ExperimentConfig,
    out_dir: Path,
    train_shards: Path,
    val_shards: Path | None,
    info: DistInfo,
    resume: bool = False,
    init: Path | None = None,
    max_steps: int | None = None,
    eval_shards: Path | None = None,
) -> Path:
    """Self-supervised training into ``out_dir``; returns the path of ``final.ckpt``. ``eval_shards``
    (KITTI 2015-style, with GT) and ``run.eval_every > 0``: a learning curve
    (mmsf.training.learning_curve)."""
    prepare_out_dir(out_dir, resume=resume, info=info)
    amp, channels_last = resolve_flags(config.run, info.device)
    torch.manual_seed(config.run.seed)  # identical initial weights on every rank (DDP also broadcasts them)

    stream = DataStream(
        name="train", urls=shard_urls(train_shards), config=config.train_data, show_progress=info.is_main
    )

    model = build_model(config.model.preset, **config.model.overrides)
    if init is not None:
        init_weights(model, init)  # initialising is not resuming: the schedule starts at step 0
    model = place_model(model, info.device, channels_last=channels_last)
    clips = config.model.normalization_calibration_clips
    # a resumed run gets its calibrated normalisation back from its own checkpoint
    resuming = resume and bool(resume_candidates(out_dir / CHECKPOINTS))
    if init is not None and clips > 0 and not resuming and is_up_to_scale(model) and not is_up_to_scale(init):
        # mmsf.wild.logit_calibration: start the normalised model from what the initialising model predicts
        means = mean_over_clips(shard_urls(train_shards), config.val_data,
                                lambda batch: logit_statistics(model, batch.left,
                                                               with_convention_camera(model, batch).k_left),
                                max_clips=clips, info=info)
        affine = set_normalization(model, means)
        log.info("disparity normalisation calibrated on up to %d clips of %s: per-level logit (std, mean) %s",
                 clips, train_shards, [(round(a, 3), round(b, 3)) for a, b in affine.tolist()])
    step_module = SelfSupStep(model, loss_config=config.loss, amp=amp)

    validate = None
    if val_shards is not None:
        val_urls = shard_urls(val_shards)

        def clip_sums(batch: ClipBatch) -> dict:
            total, parts, _ = step_module.selfsup(batch, detach_disparity=False)
            return {name: (float(v), 1) for name, v in {"total": total, **parts}.items()}

        def validate() -> dict[str, float]:
            return mean_over_clips(
                val_urls, config.val_data, clip_sums, max_clips=config.run.val_clips, info=info
            )

    curve = None
    if eval_shards is not None and config.run.eval_every > 0:
        curve = LearningCurve(data_dir=eval_shards, hw=(config.val_data.height, config.val_data.width),
                              every=config.run.eval_every, max_images=config.run.eval_images,
                              diagnostics=config.run.eval_diagnostics, out_dir=out_dir, device=info.device,
                              config=to_dict(config))
    elif eval_shards is not None:
        log.warning("--eval-shards given but run.eval_every is 0: no learning curve")

    return fit(start(out_dir=out_dir, info=info, model=model, step_module=step_module, streams=[stream],
                     validate=validate, val_key="total", config=config, resume=resume, max_steps=max_steps,
                     learning_curve=curve))
