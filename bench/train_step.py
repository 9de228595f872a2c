"""Seconds per optimizer step of the training recipes at the synthetic recipe's resolution.

Measures, side by side in one run on the same random clip: a self-supervised step (left pass with
gradients + right-view pass under no_grad + loss + backward + Adam) and a fine-tuning step on a clip with
ground truth (the same plus the flipped pass with gradients and the supervised terms); then the split of
the self-supervised step into its parts (the same calls as ``SelfSupStep``, timed one by one).

    .venv/bin/python bench/train_step.py [--steps 3] [--threads N] [--config EXPERIMENT.yaml]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from mmsf.config import load_config
from mmsf.data.loading.batch import ClipBatch, KittiGT
from mmsf.losses import FinetuneLossConfig, selfsup_loss
from mmsf.models import build_model
from mmsf.models.postprocess import flipped_forward
from mmsf.training.config import ExperimentConfig
from mmsf.training.fit import as_float32
from mmsf.training.self_supervised import SelfSupStep
from mmsf.training.semi_supervised import FinetuneStep
from mmsf.utils.memory import keep_freed_memory

ROOT = Path(__file__).resolve().parent.parent


def clip(height: int, width: int, *, with_gt: bool) -> ClipBatch:
    gen = torch.Generator().manual_seed(0)
    k = torch.tensor([[[0.58 * width, 0.0, width / 2], [0.0, 1.9 * height, height / 2], [0.0, 0.0, 1.0]]])
    gt = None
    if with_gt:
        hg, wg = 2 * height, 2 * width
        ones = torch.ones((1, 1, hg, wg), dtype=torch.bool)
        disp = torch.rand((1, 1, hg, wg), generator=gen) * 50
        flow = torch.randn((1, 2, hg, wg), generator=gen) * 10
        maps = {
            f"{n}{s}": ones if s else disp
            for n in ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1")
            for s in ("", "_valid")
        }
        gt = KittiGT(
            **maps,
            flow_occ=flow,
            flow_occ_valid=ones,
            flow_noc=flow,
            flow_noc_valid=ones,
            obj_map=torch.zeros((1, 1, hg, wg), dtype=torch.int64),
            k=k * 2,
        )
    return ClipBatch(
        left=torch.rand((1, 5, 3, height, width), generator=gen),
        right=torch.rand((1, 5, 3, height, width), generator=gen),
        k_left=k,
        k_right=k.clone(),
        baseline=torch.tensor([0.54]),
        keys=["bench"],
        gt=gt,
    )


def optimizer_step(step_module, batch):
    """A function doing one training step (loss, backward, Adam) of ``step_module`` on ``batch``."""
    optimizer = torch.optim.Adam(step_module.parameters(), lr=1e-5)

    def one():
        optimizer.zero_grad(set_to_none=True)
        total, _, _ = step_module(batch, False)
        total.backward()
        optimizer.step()

    return one


def seconds_per_step(step_module, batch, steps: int) -> float:
    one = optimizer_step(step_module, batch)
    one()  # warm-up
    start = time.perf_counter()
    for _ in range(steps):
        one()
    return (time.perf_counter() - start) / steps


def selfsup_split(model, loss_config, batch: ClipBatch, steps: int) -> dict[str, float]:
    """Mean seconds of each part of a self-supervised step: left forward (with gradients), right-view
    forward (no_grad), loss, backward, Adam update."""
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-5)
    parts: dict[str, float] = {}

    def timed(name, fn):
        start = time.perf_counter()
        out = fn()
        parts[name] = parts.get(name, 0.0) + time.perf_counter() - start
        return out

    for i in range(steps + 1):
        if i == 1:  # the first round is the warm-up
            parts.clear()
        optimizer.zero_grad(set_to_none=True)
        output = timed("forward (left, with gradients)", lambda: as_float32(model(batch.left, batch.k_left)))
        with torch.no_grad():
            right = timed("forward (right view, no_grad)",
                          lambda: flipped_forward(model, batch.right, batch.k_right))
        total, _ = timed("loss", lambda out=output, r=right: selfsup_loss(
            left=batch.left, right=batch.right, k_left=batch.k_left, output=out,
            disparity_right=[d.float() for d in r.disparity], baseline=batch.baseline,
            detach_disparity=False, config=loss_config))
        timed("backward", total.backward)
        timed("optimizer", optimizer.step)
    return {name: t / steps for name, t in parts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs/experiments/synthetic_selfsup.yaml")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    keep_freed_memory()  # as every mmsf command does (mmsf.utils.memory; bench/memory.py)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.config, ExperimentConfig)
    h, w = cfg.train_data.height, cfg.train_data.width
    torch.manual_seed(0)
    model = build_model(cfg.model.preset, **cfg.model.overrides)
    selfsup = seconds_per_step(
        SelfSupStep(model, loss_config=cfg.loss, amp=False), clip(h, w, with_gt=False), args.steps
    )
    finetune = seconds_per_step(
        FinetuneStep(model, loss_config=cfg.loss, finetune_config=FinetuneLossConfig(), amp=False),
        clip(h, w, with_gt=True),
        args.steps,
    )
    print(f"{h}x{w}, preset {cfg.model.preset}, {torch.get_num_threads()} threads, {args.steps} timed steps")
    print(f"self-supervised step: {selfsup:.3f} s ({1 / selfsup:.2f} steps/s)")
    print(f"fine-tuning step (KITTI clip): {finetune:.3f} s ({1 / finetune:.2f} steps/s)")
    print(f"ratio fine-tuning / self-supervised: {finetune / selfsup:.2f}")
    split = selfsup_split(model, cfg.loss, clip(h, w, with_gt=False), args.steps)
    whole = sum(split.values())
    print(f"self-supervised step, split ({whole:.3f} s in all):")
    for name, t in split.items():
        print(f"  {name:32s} {t:.3f} s  {100 * t / whole:5.1f} %")


if __name__ == "__main__":
    main()
