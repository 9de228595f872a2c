"""The optimisation loop shared by self-supervised training and fine-tuning.

``settle_config_change`` (before a resume) moves a run made under another config aside when asked to;
``start`` makes the optimizer and the per-iteration schedule and restores ``latest`` when resuming;
``fit`` runs ``train_step`` until the stop step, logging, validating, checkpointing on the way, and
writes ``final.ckpt`` last. What differs between training and fine-tuning (the step module, the
data streams, the validation) is passed in.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import hashlib
import logging
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torch import nn

from mmsf.config import save_config, to_dict
from mmsf.models.checkpoint import read_checkpoint
from mmsf.training import run_checkpoints
from mmsf.training.config import ExperimentConfig, FinetuneConfig, RunConfig
from mmsf.training.distributed import DistInfo, all_gather_objects, all_reduce_mean, barrier
from mmsf.training.learning_curve import CURVE_PNG
from mmsf.training.run_log import TRAIN_LOG, Meter, RunLogger, prediction_pictures
from mmsf.training.schedule import build_scheduler, detach_disparity_at
from mmsf.training.streams import DataStream
from mmsf.utils.io import atomic_write_json
from mmsf.utils.precision import resolve_precision
from mmsf.wild.camera import with_convention_camera

log = logging.getLogger(__name__)

MAX_CONSECUTIVE_SKIPS = 10  # non-finite gradients this many steps in a row: the run has diverged
CONFIG_CHANGE_POLICIES = ("error", "restart")
CHECKPOINTS = "checkpoints"
STALE = "stale"
RUN_INFO = "run.json"  # the run's CPU thread count (mmsf.training.run_folder)
# What a run writes into its directory (this module, run_checkpoints.py, run_log.py, learning_curve.py,
# run_folder.py). checkpoints/ comes last: it is what makes the run resumable, so a crash part-way
# through moving leaves it in place and the next start detects the change again and moves the rest.
RUN_FILES = (run_checkpoints.FINAL, "config.yaml", RUN_INFO, TRAIN_LOG, CURVE_PNG, "tensorboard", "ranks",
             CHECKPOINTS)


def autocast(device: torch.device, enabled: bool):
    """bf16 autocast (no GradScaler needed for bf16) or nothing."""
    return (
        torch.autocast(device_type=device.type, dtype=torch.bfloat16) if enabled else contextlib.nullcontext()
    )


def as_float32(output):
    """A SceneFlowOutput with every tensor in float32: the losses run outside autocast."""
    return output.map(lambda disparity: disparity.float(), lambda sceneflow: sceneflow.float())


def resolve_flags(run: RunConfig, device: torch.device) -> tuple[bool, bool]:
    """(amp, channels_last). amp (bf16 autocast): the config value, or when unset the training ``auto`` of
    ``mmsf.utils.precision`` (bf16 on CUDA and on CPUs with native bf16); channels_last: the config value,
    or on with CUDA / off on CPU when unset."""
    choice = "auto" if run.amp is None else ("bf16" if run.amp else "fp32")
    return (
        resolve_precision(choice, device, task="training") == "bf16",
        device.type == "cuda" if run.channels_last is None else run.channels_last,
    )


def state_hash(model: nn.Module) -> str:
    """sha256 over the state dict (sorted keys, raw bytes): equal iff two replicas hold identical weights."""
    digest = hashlib.sha256()
    for key, tensor in sorted(model.state_dict().items()):
        digest.update(key.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def refuse_existing_run(out_dir: Path, *, resume: bool) -> None:
    """Refuse to overwrite an existing run unless resuming."""
    existing = [p for p in (out_dir / CHECKPOINTS / run_checkpoints.LATEST, out_dir / run_checkpoints.FINAL)
                if p.exists()]
    if existing and not resume:
        raise ValueError(
            f"{out_dir}: already holds a run ({existing[0].name}); pass --resume to continue it "
            "or choose another --out"
        )


def prepare_out_dir(out_dir: Path, *, resume: bool, info: DistInfo) -> None:
    """Refuse to overwrite an existing run unless resuming; create ``out_dir``."""
    refuse_existing_run(out_dir, resume=resume)
    if info.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    barrier(info)


def move_stale_run(out_dir: Path, *, step: int) -> Path:
    """Rename the run files of ``out_dir`` into ``out_dir/stale/<UTC time>-step<step>/``; -> that folder.

    Renames only (same filesystem, nothing copied or deleted); files of ``out_dir`` that are not in
    ``RUN_FILES`` stay where they are.
    """
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    (out_dir / STALE).mkdir(exist_ok=True)
    dest, attempt = out_dir / STALE / f"{stamp}-step{step}", 1
    while True:
        try:
            dest.mkdir()
            break
        except FileExistsError:  # two restarts within one second
            attempt += 1
            dest = out_dir / STALE / f"{stamp}-step{step}-{attempt}"
    for name in RUN_FILES:
        if (out_dir / name).exists():
            (out_dir / name).rename(dest / name)
    return dest


def _retire_changed_run(out_dir: Path, *, config_dict: dict) -> str | None:
    """Move the run aside if its resume checkpoint was written under another config; -> where, or None."""
    found = run_checkpoints.find_resume_checkpoint(out_dir / CHECKPOINTS)
    if found is None:
        return None
    path, payload = found
    diffs = run_checkpoints.checkpoint_config_differences(payload, path, config=config_dict)
    if not diffs:
        return None
    step = int(run_checkpoints.checkpoint_extra(payload, path)["step"])
    dest = move_stale_run(out_dir, step=step)
    log.warning(
        "%s: the experiment config differs from the checkpoint's (%s): the old run (step %d) was moved to "
        "%s; starting again at step 0",
        path,
        "; ".join(diffs),
        step,
        dest,
    )
    return str(dest)


def settle_config_change(out_dir: Path, *, config, info: DistInfo, on_config_change: str) -> Path | None:
    """Before a resume: what to do when ``out_dir``'s checkpoint was written under a different config.

    ``error``: nothing here (``start`` refuses the resume, naming the keys). ``restart``: the whole old
    run is moved to ``out_dir/stale/<UTC time>-step<N>/`` so that ``start`` finds no checkpoint and
    begins at step 0. Call on every rank: rank 0 alone reads and moves, the others get its outcome
    (also its failure, so that no rank is left waiting). Returns the stale folder, or None.
    """
    if on_config_change not in CONFIG_CHANGE_POLICIES:
        raise ValueError(
            f"--on-config-change must be one of {', '.join(CONFIG_CHANGE_POLICIES)}, got {on_config_change!r}"
        )
    if on_config_change == "error":
        return None
    outcome, error = None, None
    if info.is_main:
        try:
            outcome = {"moved": _retire_changed_run(out_dir, config_dict=to_dict(config))}
        except Exception as exc:  # handed to the other ranks below, then raised here
            outcome, error = {"error": f"{type(exc).__name__}: {exc}"}, exc
    outcome = all_gather_objects(outcome, info=info)[0]
    if error is not None:
        raise error
    if "error" in outcome:
        raise RuntimeError(f"rank 0 could not check {out_dir} for a config change: {outcome['error']}")
    return None if outcome["moved"] is None else Path(outcome["moved"])


def init_weights(model: nn.Module, init: Path) -> None:
    """Copy the weights of ``init`` (a checkpoint of the same architecture) into ``model``."""
    payload = read_checkpoint(init, map_location="cpu")
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        raise ValueError(f"{init}: weights do not fit the configured model: {exc}") from None


@dataclasses.dataclass
class Run:
    """Everything ``fit`` needs."""

    out_dir: Path
    info: DistInfo
    model: nn.Module  # the bare model: checkpoints hold its weights
    # forward(batch, detach_disparity) -> (total, parts, output); DDP-wrapped when distributed
    step_module: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    streams: Sequence[DataStream]  # step s draws its clip from streams[s % len(streams)]
    validate: Callable[[], dict[str, float]] | None  # -> metrics; metrics[val_key] is minimised for best.ckpt
    val_key: str
    run_config: RunConfig
    detach_steps: int
    total_steps: int  # the schedule's length
    stop_step: int  # min(total_steps, --max-steps)
    config: dict  # the resolved experiment config
    state: run_checkpoints.TrainingState
    # mmsf.training.learning_curve.LearningCurve (or None): devkit metrics every run.eval_every steps
    learning_curve: object | None = None


def place_model(model: nn.Module, device: torch.device, *, channels_last: bool) -> nn.Module:
    """``model`` on ``device``, its weights in the channels-last memory format when ``channels_last``."""
    return model.to(device, memory_format=torch.channels_last if channels_last else torch.preserve_format)


def start(
    *,
    out_dir: Path,
    info: DistInfo,
    model: nn.Module,
    step_module: nn.Module,
    streams: Sequence[DataStream],
    validate,
    val_key: str,
    config: ExperimentConfig | FinetuneConfig,
    resume: bool,
    max_steps: int | None,
    learning_curve=None,
) -> Run:
    """Make optimizer and scheduler from ``config`` (its optimizer, schedule, run and detach_steps, the
    sections train and finetune share); restore everything from ``latest`` when resuming."""
    optimizer_config, schedule = config.optimizer, config.schedule
    optimizer = torch.optim.Adam(
        model.parameters(),
        lr=optimizer_config.lr,
        betas=optimizer_config.betas,
        eps=optimizer_config.eps,
        weight_decay=optimizer_config.weight_decay,
    )
    scheduler = build_scheduler(optimizer, milestones=schedule.milestones, gamma=schedule.gamma,
                                warmup_steps=schedule.warmup_steps)
    config_dict = to_dict(config)
    state = run_checkpoints.TrainingState()
    found = run_checkpoints.find_resume_checkpoint(out_dir / CHECKPOINTS) if resume else None
    if found is not None:
        path, payload = found
        state = run_checkpoints.restore_training(
            payload,
            path,
            model=model,
            optimizer=optimizer,
            scheduler=scheduler,
            config=config_dict,
            device=info.device,
        )
        positions = state.data[info.rank] if len(state.data) == info.world_size else state.data[0]
        if len(state.data) != info.world_size:
            log.warning(
                "%s was written by %d ranks, this run has %d: data positions are approximate",
                path,
                len(state.data),
                info.world_size,
            )
        for stream in streams:
            stream.load_state_dict(positions[stream.name])
        log.info("resumed from %s at step %d", path, state.step)
    elif resume:
        log.info("%s: no checkpoint yet; starting at step 0", out_dir / CHECKPOINTS)
    if info.is_main:  # only now: a resume with a different config must not overwrite the run's config.yaml
        save_config(config, out_dir / "config.yaml")
    if info.distributed:
        # find_unused_parameters: the `official` level-0 LSTM weights never get a gradient (released
        # models/modules_sceneflow.py: the level-0 MonoSceneFlowDecoder_LSTM's conv_lstm).
        step_module = nn.parallel.DistributedDataParallel(step_module, find_unused_parameters=True)
    stop = schedule.total_steps if max_steps is None else min(schedule.total_steps, max_steps)
    return Run(
        out_dir=out_dir,
        info=info,
        model=model,
        step_module=step_module,
        optimizer=optimizer,
        scheduler=scheduler,
        streams=streams,
        validate=validate,
        val_key=val_key,
        run_config=config.run,
        detach_steps=config.detach_steps,
        total_steps=schedule.total_steps,
        stop_step=stop,
        config=config_dict,
        state=state,
        learning_curve=learning_curve,
    )


def train_step(run: Run, batch) -> tuple[dict[str, float], object, bool]:
    """One Adam update on one clip. -> (loss parts as floats, output, whether the update was applied)."""
    run.step_module.train()
    detach = detach_disparity_at(step=run.state.step, detach_steps=run.detach_steps)
    run.optimizer.zero_grad(set_to_none=True)
    total, parts, output = run.step_module(batch, detach)
    total.backward()
    # Gradients are identical on all ranks after DDP's all-reduce, so every rank takes the same decision.
    grads = [p.grad for p in run.model.parameters() if p.grad is not None]
    finite = bool(torch.stack([torch.isfinite(g).all() for g in grads]).all()) if grads else True
    finite = finite and bool(torch.isfinite(total.detach()))  # a non-finite loss is skipped the same way
    if finite:
        run.optimizer.step()
        _check_weights(run)
    run.scheduler.step()
    values = {"total": float(total.detach()), **{k: float(v.detach()) for k, v in parts.items()}}
    return values, output, finite


def _check_weights(run: Run) -> None:
    """Abort when an update made a weight non-finite (finite gradients, but e.g. an infinite learning
    rate): nothing after it can be right, and no checkpoint must be written from such weights."""
    params = list(run.model.parameters())
    if not params or bool(torch.stack([torch.isfinite(p.detach()).all() for p in params]).all()):
        return
    bad = [name for name, p in run.model.named_parameters() if not bool(torch.isfinite(p.detach()).all())]
    lr = run.optimizer.param_groups[0]["lr"]
    raise RuntimeError(f"step {run.state.step}: the optimizer update made {len(bad)} weight tensors "
                       f"non-finite (e.g. {bad[0]}) at learning rate {lr:g}; training stopped, no checkpoint "
                       f"written from them (check optimizer.lr and the schedule)")


def _check_skips(skips: int, *, step: int, keys: list[str]) -> int:
    """Count consecutive skipped updates; too many in a row means the run has diverged."""
    if skips:
        log.warning("step %d: non-finite loss or gradients (clips %s); update skipped", step, keys)
    if skips >= MAX_CONSECUTIVE_SKIPS:
        raise RuntimeError(f"{skips} consecutive steps with a non-finite loss or gradients up to step "
                           f"{step}: diverged; training stopped")
    return skips


def _pictures(model, batch, output) -> dict:
    """Pictures of sample 0's last centre frame (frame T-2 of the clip, output time step -1), drawn with the
    camera the model saw (a model trained in the wild has its own, mmsf.wild.camera)."""
    return prediction_pictures(
        image=batch.left[0, -2],
        disparity=output.disparity[0][0, -1],
        sceneflow=output.sceneflow_forward[0][0, -1],
        intrinsics=with_convention_camera(model, batch).k_left[0],
    )


def _due(step: int, interval: int) -> bool:
    return interval > 0 and step % interval == 0


def _validate(run: Run, logger: RunLogger) -> None:
    run.model.eval()
    metrics = run.validate()
    value = metrics[run.val_key]
    logger.scalars(run.state.step, metrics, group="val")
    if math.isfinite(value) and (run.state.best_value is None or value < run.state.best_value):
        run.state.best_value, run.state.best_step = value, run.state.step
        if run.info.is_main:
            run_checkpoints.save_weights(
                run.out_dir / CHECKPOINTS / run_checkpoints.BEST,
                model=run.model,
                kind="best",
                step=run.state.step,
                config=run.config,
                extra={"val_key": run.val_key, "val_value": value, "val_metrics": metrics},
            )
    run.model.train()


def _learning_curve(run: Run, logger: RunLogger, *, last: bool) -> None:
    """The learning-curve hook: rank 0 scores the current weights in-process when due (the others wait)."""
    curve = run.learning_curve
    if curve is None or not curve.due(run.state.step, last=last):
        return
    if run.info.is_main:
        run.model.eval()
        try:
            curve.run(run.model, run.state.step, logger)
        finally:
            run.model.train()
    barrier(run.info)


def _save_latest(run: Run, logger: RunLogger) -> None:
    # Every rank's stream position: ranks reading finite (non-resampled) shards end epochs at different steps.
    run.state.data = all_gather_objects({s.name: s.state_dict() for s in run.streams}, info=run.info)
    logger.flush()
    if run.info.is_main:
        run_checkpoints.save_latest(
            run.out_dir / CHECKPOINTS,
            model=run.model,
            optimizer=run.optimizer,
            scheduler=run.scheduler,
            state=run.state,
            config=run.config,
            device=run.info.device,
        )
    barrier(run.info)


def fit(run: Run) -> Path:
    """Train from ``run.state.step`` to ``run.stop_step``; returns the path of ``final.ckpt``."""
    info, cfg = run.info, run.run_config
    resumed = run.state.step > 0
    logger = RunLogger(
        run.out_dir, rank=info.rank, total_steps=run.stop_step, start_step=run.state.step, resumed=resumed
    )
    logger.event(
        "resume" if resumed else "start",
        run.state.step,
        world_size=info.world_size,
        device=str(info.device),
        code_version=run_checkpoints.code_version(),
        stop_step=run.stop_step,
        threads=torch.get_num_threads(),
        precision="bf16" if resolve_flags(cfg, info.device)[0] else "fp32",  # what the steps compute in
    )
    skips = applied_updates = 0
    first_step = run.state.step
    meter = Meter()  # loss parts averaged over the log interval
    try:
        if run.state.step == 0:
            _learning_curve(run, logger, last=False)
        while run.state.step < run.stop_step:
            batch = next(run.streams[run.state.step % len(run.streams)]).to(info.device).normalised()
            lr = run.optimizer.param_groups[0]["lr"]  # the rate of this update (logged)
            values, output, applied = train_step(run, batch)
            skips = _check_skips(0 if applied else skips + 1, step=run.state.step, keys=batch.keys)
            applied_updates += applied
            run.state.step += 1
            step, last = run.state.step, run.state.step == run.stop_step
            logger.sample_keys(step, batch.keys)
            logger.advance(1, loss=values["total"])
            meter.add({**values, "skipped": float(not applied)})
            if _due(step, cfg.log_interval) or last:
                means = all_reduce_mean(meter.pop(), info=info)
                clips = info.world_size * batch.left.shape[0]
                logger.scalars(
                    step, {**means, "lr": lr, "clips_per_s": logger.throughput(step, clips)}, group="train"
                )
            if info.is_main and _due(step, cfg.image_every):
                logger.images(step, _pictures(run.model, batch, output))
            if run.validate is not None and (_due(step, cfg.val_interval) or last):
                _validate(run, logger)
            _learning_curve(run, logger, last=last)
            if _due(step, cfg.ckpt_interval) or last:
                _save_latest(run, logger)
        if run.state.step > first_step and not applied_updates:
            # fewer steps than MAX_CONSECUTIVE_SKIPS, all skipped: this run learnt nothing
            raise RuntimeError(f"every update of steps {first_step + 1}..{run.state.step} had a non-finite "
                               "loss or gradients, so none was applied: training stopped, no final.ckpt")
        return _finish(run, logger)
    finally:
        logger.close()


def _finish(run: Run, logger: RunLogger) -> Path:
    """Check that all replicas agree, then write final.ckpt (the stage's output) last."""
    digest = state_hash(run.model)
    atomic_write_json(
        run.out_dir / "ranks" / f"rank-{run.info.rank:03d}.json",
        {"rank": run.info.rank, "step": run.state.step, "state_sha256": digest},
    )
    digests = all_gather_objects(digest, info=run.info)
    if len(set(digests)) != 1:
        raise RuntimeError(f"replicas hold different weights at step {run.state.step}: {digests}")
    final = run.out_dir / run_checkpoints.FINAL
    if run.info.is_main:
        run_checkpoints.save_weights(
            final,
            model=run.model,
            kind="final",
            step=run.state.step,
            config=run.config,
            extra={
                "best_value": run.state.best_value,
                "best_step": run.state.best_step,
                "total_steps": run.total_steps,
            },
        )
    logger.event("end", run.state.step, final=str(final), best_value=run.state.best_value)
    barrier(run.info)
    return final
