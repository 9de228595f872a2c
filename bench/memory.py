"""Benchmark ``mmsf.utils.memory.keep_freed_memory`` (what every ``mmsf`` command does at start): the
network's forward pass and a self-supervised training step, each in fresh processes with freed memory
kept (the default) and handed back to the kernel (glibc's defaults, ``MMSF_KEEP_FREED_MEMORY=0``).

    .venv/bin/python bench/memory.py                       # 128x416 forward, 64x208 training step
    .venv/bin/python bench/memory.py --size 256x832 --threads 2 --rounds 3

Per round each workload runs once in each setting, in alternating order, each in its own interpreter;
the printed ratio is the median over rounds of (glibc default time / kept time), next to the minor page
faults per iteration. Peak RSS is printed too: keeping freed memory keeps the process at its peak.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def child(workload: str, size: tuple[int, int], threads: int, iters: int) -> dict:
    from mmsf.utils.memory import keep_freed_memory

    kept = keep_freed_memory()
    import torch

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    from mmsf.models import build_model

    model = build_model("mmsf")
    h, w = size
    if workload == "forward":
        model.eval()
        frames = torch.rand(1, 5, 3, h, w)
        k = torch.tensor([[0.87 * w, 0.0, w / 2], [0.0, 2.8 * h, h / 2], [0.0, 0.0, 1.0]])[None]

        def one():
            with torch.no_grad():
                model(frames, k)
    else:
        from train_step import clip, optimizer_step  # bench/train_step.py

        from mmsf.config import load_config
        from mmsf.training.config import ExperimentConfig
        from mmsf.training.self_supervised import SelfSupStep

        cfg = load_config(ROOT / "configs/experiments/synthetic_selfsup.yaml", ExperimentConfig)
        one = optimizer_step(SelfSupStep(model, loss_config=cfg.loss, amp=False), clip(h, w, with_gt=False))

    one()  # warm-up
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    start = time.perf_counter()
    for _ in range(iters):
        one()
    seconds = (time.perf_counter() - start) / iters
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / iters
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"kept": kept, "seconds": seconds, "faults": faults, "rss_mib": rss}


def run_child(workload: str, keep: bool, args) -> dict:
    env = {**os.environ, "MMSF_KEEP_FREED_MEMORY": "1" if keep else "0"}
    size = args.size if workload == "forward" else args.train_size
    cmd = [sys.executable, __file__, "--child", workload, "--size", f"{size[0]}x{size[1]}",
           "--threads", str(args.threads), "--iters", str(args.iters)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    result = json.loads(out.strip().splitlines()[-1])
    if result["kept"] != keep:
        raise RuntimeError(f"{workload}: keep_freed_memory() gave {result['kept']}, expected {keep} "
                           f"(not glibc?)")
    return result


def main() -> None:
    from common import parse_size  # bench/common.py, beside this script

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=parse_size, default=(128, 416), help="forward: network input HxW")
    parser.add_argument("--train-size", type=parse_size, default=(64, 208), help="training step: HxW")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--iters", type=int, default=3, help="timed iterations per process")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--workloads", default="forward,train")
    parser.add_argument("--child", choices=("forward", "train"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.size, args.threads, args.iters)))
        return
    workloads = [w for w in args.workloads.split(",") if w]
    print(f"{args.threads} thread(s), {args.iters} timed iterations per process, {args.rounds} rounds; "
          f"forward 1x5x3x{args.size[0]}x{args.size[1]}, training step {args.train_size[0]}x"
          f"{args.train_size[1]} (self-supervised, Adam)")
    for workload in workloads:
        rounds = []
        for r in range(args.rounds):
            order = (True, False) if r % 2 == 0 else (False, True)
            rounds.append({keep: run_child(workload, keep, args) for keep in order})
        mid = len(rounds) // 2

        def median(key, keep, rounds=rounds, mid=mid):
            return sorted(rd[keep][key] for rd in rounds)[mid]

        ratio = sorted(rd[False]["seconds"] / rd[True]["seconds"] for rd in rounds)[mid]
        for keep, label in ((False, "glibc default"), (True, "kept (mmsf)")):
            print(f"  {workload:8s} {label:14s} {median('seconds', keep):7.3f} s  "
                  f"{median('faults', keep):9.0f} minor faults/iter  "
                  f"peak RSS {median('rss_mib', keep):6.0f} MiB")
        print(f"  {workload:8s} speed-up from keeping freed memory: {ratio:.2f}x")


if __name__ == "__main__":
    main()
