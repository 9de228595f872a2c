"""Benchmark the Multi-Mono-SF network: forward time per time step, parameters, peak memory, and the
overhead ratio = model forward time / time of its convolutions alone on the same shapes.

    .venv/bin/python bench/model.py                      # CPU default: 128x416, < 1 min
    .venv/bin/python bench/model.py --size 256x832       # the paper's resolution
    .venv/bin/python bench/model.py --preset official --profile

On CUDA the model runs in channels_last under bf16 autocast (``--fp32`` to disable); ``--compile`` wraps
it in torch.compile. Both timings come from the same run, side by side.
"""

from __future__ import annotations

import argparse
import contextlib
import resource
import time

import torch
from common import parse_size, sync  # bench/common.py
from torch import nn

from mmsf.models import build_model
from mmsf.utils.memory import keep_freed_memory


def timed_pair(fn_a, fn_b, device: torch.device, repeats: int) -> tuple[float, float, float]:
    """Median times of ``fn_a`` and ``fn_b`` and the median of their per-round ratio.

    The two are run alternately (after one warm-up each) so that a shared machine's load drifts affect
    both alike; the ratio of each round is taken before the median.
    """
    def once(fn):
        sync(device)
        start = time.perf_counter()
        fn()
        sync(device)
        return time.perf_counter() - start

    once(fn_a)
    once(fn_b)
    rounds = [(once(fn_a), once(fn_b)) for _ in range(repeats)]
    a, b = zip(*rounds)
    ratios = sorted(x / y for x, y in rounds)
    return sorted(a)[len(a) // 2], sorted(b)[len(b) // 2], ratios[len(ratios) // 2]


def record_convs(model: nn.Module, run) -> list[tuple[nn.Conv2d, torch.Size, torch.dtype, bool]]:
    """(conv, input shape, input dtype, channels_last) of every Conv2d call during ``run()``."""
    calls = []

    def hook(module, inputs):
        x = inputs[0]
        calls.append((module, x.shape, x.dtype, x.is_contiguous(memory_format=torch.channels_last)))

    handles = [m.register_forward_pre_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    try:
        run()
    finally:
        for h in handles:
            h.remove()
    return calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="mmsf")
    parser.add_argument("--size", type=parse_size, default=None,
                        help="HxW (default 128x416 on CPU, 256x832 on CUDA)")
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    parser.add_argument("--fp32", action="store_true", help="CUDA: no bf16 autocast / channels_last")
    parser.add_argument("--compile", action="store_true", help="wrap the model in torch.compile")
    parser.add_argument("--profile", action="store_true", help="print the top operators by self time")
    args = parser.parse_args()
    keep_freed_memory()  # as every mmsf command does (mmsf.utils.memory; bench/memory.py)

    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    h, w = args.size or ((256, 832) if device.type == "cuda" else (128, 416))
    frames_per_clip = 2 if args.preset == "baseline_2frame" else args.frames
    fast = device.type == "cuda" and not args.fp32
    model = build_model(args.preset).eval().to(device)
    if fast:
        model = model.to(memory_format=torch.channels_last)
    net = torch.compile(model) if args.compile else model
    frames = torch.rand(1, frames_per_clip, 3, h, w, device=device)
    k = torch.tensor([[0.87 * w, 0.0, w / 2], [0.0, 2.8 * h, h / 2], [0.0, 0.0, 1.0]], device=device)[None]
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if fast else contextlib.nullcontext()
    steps = frames_per_clip - (1 if args.preset == "baseline_2frame" else 2)

    def forward():
        with torch.no_grad(), autocast:
            net(frames, k)

    calls = record_convs(model, forward)
    fmt = torch.channels_last
    inputs = [torch.randn(shape, device=device, dtype=dtype).contiguous(memory_format=fmt if cl else
                                                                         torch.contiguous_format)
              for _, shape, dtype, cl in calls]

    def convs_only():
        with torch.no_grad(), autocast:
            for (conv, *_), x in zip(calls, inputs):
                conv(x)

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t_model, t_conv, ratio = timed_pair(forward, convs_only, device, args.repeats)
    peak = (f"{torch.cuda.max_memory_allocated() / 2**20:.0f} MiB (CUDA allocated, incl. conv inputs)"
            if device.type == "cuda"
            else f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB (process max RSS)")
    params = sum(p.numel() for p in model.parameters())
    where = f"{device} ({torch.get_num_threads()} threads)" if device.type == "cpu" else str(device)
    print(f"device {where} | preset {args.preset} | input 1x{frames_per_clip}x3x{h}x{w} | "
          f"{'bf16 autocast + channels_last' if fast else 'fp32'}{' + compile' if args.compile else ''}")
    print(f"parameters          {params:,}")
    print(f"forward per clip    {t_model * 1e3:8.1f} ms   ({steps} time steps)")
    print(f"forward per step    {t_model / steps * 1e3:8.1f} ms")
    print(f"convolutions only   {t_conv * 1e3:8.1f} ms   ({len(calls)} conv calls)")
    print(f"overhead ratio      {ratio:8.2f}    (model / its convs, median of paired rounds; target <= 1.5)")
    print(f"peak memory         {peak}")
    if args.profile:
        with torch.profiler.profile() as prof:
            forward()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()
