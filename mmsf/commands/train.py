"""``mmsf train``: self-supervised training (resumable; runs as one process or under torchrun)."""

from __future__ import annotations

import argparse
import dataclasses
import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags shared by ``train`` and ``finetune``."""
    parser.add_argument("--config", required=True, type=Path, help="experiment YAML (configs/experiments/)")
    parser.add_argument(
        "--out",
        required=True,
        type=Path,
        help="run directory: final.ckpt, checkpoints/, config.yaml, train_log.jsonl, tensorboard/",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue from OUT/checkpoints/latest.ckpt (start at step 0 if OUT has none yet)",
    )
    parser.add_argument(
        "--on-config-change",
        choices=("error", "restart"),
        default="error",
        help="with --resume, when OUT's latest checkpoint was written under a different experiment config: "
        "error = refuse, naming the keys that differ; restart = move the old run (checkpoints/, "
        "config.yaml, run.json, train_log.jsonl, tensorboard/, ranks/, final.ckpt) to "
        "OUT/stale/<UTC time>-step<N>/ and start at step 0",
    )
    parser.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        default="auto",
        help="auto = CUDA when available (under torchrun: the GPU of LOCAL_RANK)",
    )
    parser.add_argument(
        "--threads",
        default=None,
        help="torch CPU threads of this process: a number, or 'auto' = the cores not busy with other work at "
        "start (the model then depends on the machine's load). Default: every core this process may use "
        "(split evenly between DDP ranks). Recorded in OUT/run.json; --resume reuses it (a different "
        "number is refused)",
    )
    parser.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="stop after this many steps (the schedule keeps its configured length)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    parser.add_argument("--train-shards", required=True, type=Path, help="shard set of the training clips")
    parser.add_argument(
        "--val-shards",
        type=Path,
        default=None,
        help="shard set of the validation clips (omit: no validation, no best.ckpt)",
    )
    parser.add_argument(
        "--eval-shards",
        type=Path,
        default=None,
        help="KITTI 2015-style shard set with GT for the learning curve (run.eval_every > 0): D1/Fl/SF "
        "logged to TensorBoard and train_log.jsonl, OUT/learning_curve.png",
    )
    parser.add_argument(
        "--init",
        type=Path,
        default=None,
        help="initialise the weights from this checkpoint (not a resume: the schedule starts at 0)",
    )
    parser.add_argument(
        "--seed-offset",
        type=int,
        default=0,
        help="add K to the experiment's run.seed and train_data.seed: replica K of one experiment (the "
        "pipeline's wild.seeds); OUT/config.yaml records the seeds used (default 0)",
    )


def check_run_arguments(args: argparse.Namespace) -> None:
    """Check the shared run-level flags (--threads is applied by ``settle_threads`` once OUT is held)."""
    if args.max_steps is not None and args.max_steps <= 0:
        raise ValueError(f"--max-steps must be positive, got {args.max_steps}")
    from mmsf.utils.threads import parse_threads

    parse_threads(args.threads)


def settle_run_directory(args: argparse.Namespace, *, config, info) -> None:
    """Apply --on-config-change to OUT before a resume, then --threads (call on every rank, with OUT held,
    before training starts)."""
    from mmsf.training.run_folder import settle_threads

    if args.resume:
        from mmsf.training.fit import settle_config_change

        settle_config_change(args.out, config=config, info=info, on_config_change=args.on_config_change)
    settle_threads(args.out, requested=args.threads, resume=args.resume, info=info)


def offset_seeds(config, offset: int):
    """``config`` (an ``ExperimentConfig``) with ``offset`` added to run.seed and train_data.seed."""
    if offset < 0:
        raise ValueError(f"--seed-offset must be >= 0, got {offset}")
    if offset == 0:
        return config
    return dataclasses.replace(
        config, run=dataclasses.replace(config.run, seed=config.run.seed + offset),
        train_data=dataclasses.replace(config.train_data, seed=config.train_data.seed + offset))


def run_experiment(args: argparse.Namespace, *, name: str, config_type: type, launch: Callable,
                   check: Callable[[], None] | None = None,
                   adjust: Callable[[Any], Any] | None = None) -> int:
    """What ``train`` and ``finetune`` share around their training function: the run-level flags, the
    experiment config (``config_type`` from --config), ``check`` (before any process group exists), the
    process group, the lock of OUT (one writer per run folder), --on-config-change and --threads, then
    ``launch`` with the config, the process group and the run-level flags (out_dir, resume, max_steps) ->
    the final checkpoint."""
    from mmsf.config import load_config
    from mmsf.training.distributed import init_distributed, shutdown_distributed
    from mmsf.training.run_folder import hold_run_folder

    check_run_arguments(args)
    config = load_config(args.config, config_type)
    if adjust is not None:
        config = adjust(config)
    if check is not None:
        check()
    info = init_distributed(device_choice=args.device)
    try:
        with hold_run_folder(args.out, info=info, what=f"mmsf {name}"):
            settle_run_directory(args, config=config, info=info)
            final = launch(config=config, info=info, out_dir=args.out, resume=args.resume,
                           max_steps=args.max_steps)
    finally:
        shutdown_distributed()
    if info.is_main:
        print(f"{name}: {final}")
    return 0


def run(args: argparse.Namespace) -> int:
    from mmsf.training.config import ExperimentConfig
    from mmsf.training.self_supervised import train

    launch = functools.partial(train, train_shards=args.train_shards, val_shards=args.val_shards,
                               init=args.init, eval_shards=args.eval_shards)
    return run_experiment(args, name="train", config_type=ExperimentConfig, launch=launch,
                          adjust=functools.partial(offset_seeds, offset=args.seed_offset))
