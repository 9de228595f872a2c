"""Benchmark the Multi-Mono-SF network in fp32 and bf16, side by side: forward time per clip and per time
step, parameters, peak memory, and the overhead ratio = model forward time / time of its convolutions
alone on the same shapes (in the same precision; on the CPU fast path with the LeakyReLU that oneDNN
fuses into them).

    .venv/bin/python bench/model.py                      # CPU default: 128x416, < 1 min
    .venv/bin/python bench/model.py --size 256x832       # the paper's resolution
    .venv/bin/python bench/model.py --preset official --profile
    .venv/bin/python bench/model.py --precisions fp32    # one precision only

``fp32-torch`` (default on the CPU) is the network in pure torch as it ran before the native CPU kernels
(``mmsf.ops.cpu_kernels``) and the sparse splat product: ``scatter_add_`` splats and the GEMM cost volume;
the speed-ups are printed against it too; ``bf16-torch`` (on request) is bf16 the same way.
``fp32-channels-last`` (on request) is fp32 with the weights in channels-last.
bf16 is ``torch.autocast(dtype=torch.bfloat16)`` with the weights in channels-last, as ``--precision bf16``
runs it (``mmsf.utils.precision.with_precision``); ``bf16-contiguous`` (on request) keeps the layout;
it is left out by default on a CPU without native bf16 (``avx512_bf16`` / ``amx_bf16``).
``--compile`` wraps the model in torch.compile.
All timings come from the same rounds: per round every (precision, forward / convolutions) is run once in
turn, so that a shared machine's load drifts affect all alike; ratios are taken per round, then the median.
"""

from __future__ import annotations

import argparse
import copy
import resource
import time

import torch
from common import median, parse_size, print_speedups, sync  # bench/common.py

from mmsf.models import build_model
from mmsf.models.layers import ConvAct, fused_conv_dtype
from mmsf.ops import cpu_kernels, splatting
from mmsf.utils.memory import keep_freed_memory
from mmsf.utils.precision import autocast, device_supports_bf16


def interleaved(fns: dict[str, object], device: torch.device, repeats: int) -> list[dict[str, float]]:
    """Seconds of every ``fns`` entry per round: one warm-up each, then ``repeats`` rounds that run them
    all in turn."""
    def once(fn):
        sync(device)
        start = time.perf_counter()
        fn()
        sync(device)
        return time.perf_counter() - start

    for fn in fns.values():
        once(fn)
    return [{name: once(fn) for name, fn in fns.items()} for _ in range(repeats)]


def record_convs(run) -> list[tuple[ConvAct, torch.Size, torch.dtype, bool]]:
    """(layer, input shape, input dtype, channels_last) of every convolution layer's call during ``run()``
    (``ConvAct.conv_act``: every convolution of the network, after ``UpConv``'s upsampling)."""
    calls = []
    original = ConvAct.conv_act

    def recording(module, x):
        calls.append((module, x.shape, x.dtype, x.is_contiguous(memory_format=torch.channels_last)))
        return original(module, x)

    ConvAct.conv_act = recording
    try:
        run()
    finally:
        ConvAct.conv_act = original
    return calls


def conv_replay(forward, device: torch.device, cast, fast: bool):
    """A function running the convolutions that ``forward()`` calls, on random inputs of the same shapes,
    dtypes and memory formats, under ``cast`` (a fresh autocast context per call), as the network runs
    them: the convolution alone, or on the CPU fast path (``fast``) oneDNN's convolution with the
    activation fused into it (which leaves nothing to separate)."""
    calls = record_convs(forward)
    formats = {True: torch.channels_last, False: torch.contiguous_format}
    inputs = [torch.randn(shape, device=device, dtype=dtype).contiguous(memory_format=formats[cl])
              for _, shape, dtype, cl in calls]

    def convs_only():
        cpu_kernels.ENABLED = fast
        try:
            with torch.no_grad(), cast():
                for (layer, *_), x in zip(calls, inputs):
                    fused = layer.negative_slope is not None and fused_conv_dtype(x, layer.conv) is not None
                    layer.conv_act(x) if fused else layer.conv(x)
        finally:
            cpu_kernels.ENABLED = True

    return convs_only, len(calls)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="mmsf")
    parser.add_argument("--size", type=parse_size, default=None,
                        help="HxW (default 128x416 on CPU, 256x832 on CUDA)")
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    parser.add_argument("--precisions", default=None,
                        help="comma-separated fp32-torch,fp32,fp32-channels-last,bf16-torch,bf16-contiguous,"
                             "bf16 (default: fp32-torch, fp32, bf16 on a CPU with native bf16; no bf16 "
                             "elsewhere, no fp32-torch on CUDA)")
    parser.add_argument("--compile", action="store_true", help="wrap the model in torch.compile")
    parser.add_argument("--profile", action="store_true", help="print the top operators by self time")
    args = parser.parse_args()
    keep_freed_memory()  # as every mmsf command does (mmsf.utils.memory; bench/memory.py)

    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    h, w = args.size or ((256, 832) if device.type == "cuda" else (128, 416))
    native = device_supports_bf16(device)
    default = (["fp32-torch"] if device.type == "cpu" else []) + ["fp32"] + (["bf16"] if native else [])
    precisions = args.precisions.split(",") if args.precisions else default
    known = ("fp32-torch", "fp32", "fp32-channels-last", "bf16-torch", "bf16-contiguous", "bf16")
    unknown = set(precisions) - set(known)
    if unknown:
        parser.error(f"--precisions: unknown {sorted(unknown)}; use {', '.join(known)}")
    frames_per_clip = 2 if args.preset == "baseline_2frame" else args.frames
    torch.manual_seed(0)
    base = build_model(args.preset).eval().to(device)
    frames = torch.rand(1, frames_per_clip, 3, h, w, device=device)
    k = torch.tensor([[0.87 * w, 0.0, w / 2], [0.0, 2.8 * h, h / 2], [0.0, 0.0, 1.0]], device=device)[None]
    steps = frames_per_clip - (1 if args.preset == "baseline_2frame" else 2)

    fns, conv_calls, forwards = {}, {}, {}
    for precision in precisions:
        model = base
        if precision in ("bf16", "bf16-torch", "fp32-channels-last"):
            model = copy.deepcopy(base).to(memory_format=torch.channels_last)
        net = torch.compile(model) if args.compile else model

        dtype_name = precision.split("-")[0]
        fast = not precision.endswith("-torch")

        def cast(dtype_name=dtype_name):
            return autocast(device, dtype_name)

        def forward(net=net, cast=cast, fast=fast):
            splatting.CPU_INFERENCE_PRODUCT = cpu_kernels.ENABLED = fast
            try:
                with torch.no_grad(), cast():
                    net(frames, k)
            finally:
                splatting.CPU_INFERENCE_PRODUCT = cpu_kernels.ENABLED = True

        fns[f"{precision} forward"] = forwards[precision] = forward
        fns[f"{precision} convs"], conv_calls[precision] = conv_replay(forward, device, cast, fast)

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    rounds = interleaved(fns, device, args.repeats)
    peak = (f"{torch.cuda.max_memory_allocated() / 2**20:.0f} MiB (CUDA allocated, incl. conv inputs)"
            if device.type == "cuda"
            else f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB (process max RSS)")
    params = sum(p.numel() for p in base.parameters())
    where = f"{device} ({torch.get_num_threads()} threads)" if device.type == "cpu" else str(device)
    print(f"device {where} | preset {args.preset} | input 1x{frames_per_clip}x3x{h}x{w} | "
          f"{args.repeats} interleaved rounds{' | compile' if args.compile else ''}"
          f"{'' if native else ' | no native bf16 on this device'}")
    print(f"parameters          {params:,}")
    print(f"{'':20s}" + "".join(f"{p:>12s}" for p in precisions))

    def row(label, values, fmt):
        print(f"{label:20s}" + "".join(format(v, fmt).rjust(12) for v in values))

    row("forward per clip ms", [median(r[f"{p} forward"] for r in rounds) * 1e3 for p in precisions], ".1f")
    row("forward per step ms", [median(r[f"{p} forward"] for r in rounds) / steps * 1e3 for p in precisions],
        ".1f")
    row("convolutions ms", [median(r[f"{p} convs"] for r in rounds) * 1e3 for p in precisions], ".1f")
    row("conv calls", [conv_calls[p] for p in precisions], "d")
    row("overhead ratio", [median(r[f"{p} forward"] / r[f"{p} convs"] for r in rounds) for p in precisions],
        ".2f")
    # On a shared machine the fastest round is the least disturbed one: the ratio of the minima as well.
    row("overhead (min/min)", [min(r[f"{p} forward"] for r in rounds) / min(r[f"{p} convs"] for r in rounds)
                               for p in precisions], ".2f")
    for reference in ("fp32-torch", "fp32", "bf16-torch"):
        if reference in precisions:
            print_speedups(rounds, reference=reference, others=precisions[precisions.index(reference) + 1:],
                           kinds=("forward",))
    print(f"peak memory         {peak}")
    print("overhead ratio: model forward / its convolutions alone, per round, median")
    if args.profile:
        for precision in precisions:
            with torch.profiler.profile() as prof:
                forwards[precision]()
            print(f"--- {precision}")
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()
