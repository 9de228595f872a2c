"""``mmsf finetune``: semi-supervised fine-tuning on KITTI 2015 + raw clips (resumable; torchrun-ready)."""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

from mmsf.commands.train import add_run_arguments, run_experiment


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    parser.add_argument(
        "--init",
        required=True,
        type=Path,
        help="checkpoint to fine-tune (self-supervised final.ckpt or a previous stage)",
    )
    parser.add_argument(
        "--kitti-shards",
        required=True,
        type=Path,
        help="KITTI 2015 shard set with ground truth (stage 1: the 160 train ids; stage 2: all 200)",
    )
    parser.add_argument(
        "--raw-shards", required=True, type=Path, help="raw clip shard set (KITTI: all 32 drives)"
    )
    parser.add_argument(
        "--val-shards",
        type=Path,
        default=None,
        help="KITTI 2015 shard set for validation (stage 1: the 40 held-out ids); omit for none",
    )


def check_trainable(init: Path) -> None:
    """Refuse an ``--init`` checkpoint whose model has no trainable weights (the constant baseline), which
    would otherwise fail deep inside the optimizer ("empty parameter list")."""
    from mmsf.models import load_checkpoint

    model = load_checkpoint(init, map_location="cpu")
    if not any(p.requires_grad for p in model.parameters()):
        raise ValueError(f"{init}: its model ({type(model).__name__}) has no trainable weights, so there is "
                         "nothing to fine-tune; pass a network checkpoint (mmsf train, or make-baseline "
                         "--kind untrained)")


def run(args: argparse.Namespace) -> int:
    from mmsf.training.config import FinetuneConfig
    from mmsf.training.semi_supervised import finetune

    launch = functools.partial(finetune, init=args.init, kitti_shards=args.kitti_shards,
                               raw_shards=args.raw_shards, val_shards=args.val_shards)
    return run_experiment(args, name="finetune", config_type=FinetuneConfig, launch=launch,
                          check=functools.partial(check_trainable, args.init))
