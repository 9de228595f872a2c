"""Seconds per optimizer step of the training recipes at the synthetic recipe's resolution, in fp32 and
bf16 (``run.amp: true``: autocast around the forward passes, as ``SelfSupStep`` runs it).

Measures, side by side in one run on the same random clip: a self-supervised step (left pass with
gradients + right-view pass under no_grad + loss + backward + Adam) and a fine-tuning step on a clip with
ground truth (the same plus the flipped pass with gradients and the supervised terms), each precision in
turn within every round (ratios per round, then the median); then the split of the self-supervised step
into its parts (the same calls as ``SelfSupStep``, timed one by one) per precision.

    .venv/bin/python bench/train_step.py [--steps 3] [--threads N] [--config EXPERIMENT.yaml]
    .venv/bin/python bench/train_step.py --size 256x832 --precisions fp32-torch,fp32,bf16-torch,bf16

bf16 is left out by default on a CPU without native bf16 (``mmsf.utils.precision``). A "-torch" variant
runs with the native CPU kernels off (``MMSF_CPU_KERNELS=0``: the pure-torch census loss and splat).
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import torch
from common import median, parse_size, print_speedups  # bench/common.py

from mmsf.config import load_config
from mmsf.data.loading.batch import ClipBatch, KittiGT
from mmsf.losses import FinetuneLossConfig, selfsup_loss
from mmsf.models import build_model
from mmsf.models.postprocess import flipped_forward
from mmsf.ops import cpu_kernels
from mmsf.training.config import ExperimentConfig
from mmsf.training.fit import as_float32
from mmsf.training.self_supervised import SelfSupStep
from mmsf.training.semi_supervised import FinetuneStep
from mmsf.utils.memory import keep_freed_memory
from mmsf.utils.precision import autocast, cpu_supports_bf16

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


def optimizer_step(step_module, batch, *, kernels: bool = True):
    """A function doing one training step (loss, backward, Adam) of ``step_module`` on ``batch``, with the
    native CPU kernels on or off."""
    optimizer = torch.optim.Adam(step_module.parameters(), lr=1e-5)

    def one():
        with cpu_kernels.switched(kernels and cpu_kernels.ENABLED):
            optimizer.zero_grad(set_to_none=True)
            total, _, _ = step_module(batch, False)
            total.backward()
            optimizer.step()

    return one


def interleaved_steps(fns: dict, steps: int) -> list[dict[str, float]]:
    """Seconds of one step of every ``fns`` entry (a function doing one step) per round: one warm-up
    step each, then ``steps`` rounds that run them all in turn."""
    for fn in fns.values():
        fn()
    rounds = []
    for _ in range(steps):
        row = {}
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            row[name] = time.perf_counter() - start
        rounds.append(row)
    return rounds


def selfsup_split(model, loss_config, batch: ClipBatch, steps: int, precision: str, *,
                  kernels: bool = True) -> dict[str, float]:
    """Mean seconds of each part of a self-supervised step: left forward (with gradients), right-view
    forward (no_grad), both under ``precision``'s autocast, loss, backward, Adam update."""
    device = batch.left.device
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-5)
    parts: dict[str, float] = {}

    def timed(name, fn):
        start = time.perf_counter()
        with cpu_kernels.switched(kernels and cpu_kernels.ENABLED):
            out = fn()
        parts[name] = parts.get(name, 0.0) + time.perf_counter() - start
        return out

    for i in range(steps + 1):
        if i == 1:  # the first round is the warm-up
            parts.clear()
        optimizer.zero_grad(set_to_none=True)
        with autocast(device, precision):
            output = timed("forward (left, with gradients)",
                           lambda: as_float32(model(batch.left, batch.k_left)))
        with torch.no_grad(), autocast(device, precision):
            right = timed("forward (right view, no_grad)",
                          lambda: flipped_forward(model, batch.right, batch.k_right))
        total, _ = timed("loss", lambda out=output, r=right: selfsup_loss(
            left=batch.left, right=batch.right, k_left=batch.k_left, output=out,
            disparity_right=[d.float() for d in r.disparity], baseline=batch.baseline,
            detach_disparity=False, config=loss_config))
        timed("backward", total.backward)
        timed("optimizer", optimizer.step)
    return {name: t / steps for name, t in parts.items()}


def _base(precision: str) -> str:
    """fp32 or bf16 of a --precisions entry."""
    return precision.removesuffix("-torch").removesuffix("-cl")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs/experiments/synthetic_selfsup.yaml")
    parser.add_argument("--size", type=parse_size, default=None, help="HxW (default: the recipe's)")
    parser.add_argument("--steps", type=int, default=3, help="timed rounds (one step of each kind each)")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--precisions", default=None,
                        help="comma-separated fp32,bf16, their channels-last fp32-cl,bf16-cl and their "
                             "pure-torch fp32-torch,bf16-torch (default: fp32,bf16 where the CPU has native "
                             "bf16)")
    parser.add_argument("--no-split", action="store_true", help="skip the split of the step into its parts")
    args = parser.parse_args()
    keep_freed_memory()  # as every mmsf command does (mmsf.utils.memory; bench/memory.py)
    if args.threads:
        torch.set_num_threads(args.threads)
    precisions = (args.precisions.split(",") if args.precisions
                  else ["fp32", "bf16"] if cpu_supports_bf16() else ["fp32"])
    cfg = load_config(args.config, ExperimentConfig)
    h, w = args.size or (cfg.train_data.height, cfg.train_data.width)
    torch.manual_seed(0)
    model = build_model(cfg.model.preset, **cfg.model.overrides)
    selfsup_clip, finetune_clip = clip(h, w, with_gt=False), clip(h, w, with_gt=True)
    fns, nets = {}, {}
    for p in precisions:
        amp = _base(p) == "bf16"
        # "-cl": the weights (and so the feature maps) in channels-last, as `run.channels_last: true` trains
        net = nets[p] = (copy.deepcopy(model).to(memory_format=torch.channels_last) if p.endswith("-cl")
                         else model)
        kernels = not p.endswith("-torch")
        fns[f"{p} self-supervised"] = optimizer_step(SelfSupStep(net, loss_config=cfg.loss, amp=amp),
                                                     selfsup_clip, kernels=kernels)
        fns[f"{p} fine-tuning"] = optimizer_step(
            FinetuneStep(net, loss_config=cfg.loss, finetune_config=FinetuneLossConfig(), amp=amp),
            finetune_clip, kernels=kernels)
    rounds = interleaved_steps(fns, args.steps)
    print(f"{h}x{w}, preset {cfg.model.preset}, {torch.get_num_threads()} threads, {args.steps} interleaved "
          f"rounds (median)")
    width = max(10, *(len(p) + 2 for p in precisions))
    print(f"{'seconds per step':28s}" + "".join(f"{p:>{width}s}" for p in precisions))
    for kind in ("self-supervised", "fine-tuning"):
        print(f"{kind + ' step':28s}" + "".join(f"{median(r[f'{p} {kind}'] for r in rounds):{width}.3f}"
                                                for p in precisions))
    for p in precisions:
        ratio = median(r[f"{p} fine-tuning"] / r[f"{p} self-supervised"] for r in rounds)
        print(f"{p}: ratio fine-tuning / self-supervised: {ratio:.2f}")
    for reference in ("fp32", "fp32-torch"):
        if reference in precisions:
            print_speedups(rounds, reference=reference, others=[p for p in precisions if p != reference],
                           kinds=("self-supervised", "fine-tuning"))
    if args.no_split:
        return
    for p in precisions:
        split = selfsup_split(nets[p], cfg.loss, selfsup_clip, args.steps, _base(p),
                              kernels=not p.endswith("-torch"))
        whole = sum(split.values())
        print(f"{p}: self-supervised step, split ({whole:.3f} s in all):")
        for name, t in split.items():
            print(f"  {name:32s} {t:.3f} s  {100 * t / whole:5.1f} %")


if __name__ == "__main__":
    main()
