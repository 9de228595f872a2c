"""The arithmetic a run computes in: float32, or bfloat16 autocast where the hardware does it natively.

``--precision auto|fp32|bf16`` (``infer``, ``evaluate``, ``export-kitti``) and ``run.amp`` (training:
``true`` = bf16, ``false`` = fp32, ``null`` = auto) choose it; ``resolve_precision`` turns the choice
into ``"fp32"`` or ``"bf16"``. Under bf16 the convolutions and matrix products run in bfloat16 (torch
autocast); the network keeps its estimates, geometry, normalisation statistics and splatting in float32
(``mmsf.models``), so outputs are float32 either way.

``auto`` is a fixed rule, not a measurement at start-up:

* CUDA: bf16 where ``torch.cuda.is_bf16_supported()`` (training and inference), as before.
* CPU: bf16 only where the CPU has native bf16 dot products (``/proc/cpuinfo`` flag ``avx512_bf16`` or
  ``amx_bf16``) and torch has oneDNN (``AUTO_BF16_CPU``: inference and training). Without those
  instructions oneDNN emulates bf16 through float32 conversions, slower than float32 itself. With them, on
  a 2-core AMD EPYC, the forward at 256x832 measured 2.2x faster than the pure-torch float32 one (with
  ``mmsf.ops.cpu_kernels``; ``bench/model.py``) and the 64x208 training step 1.18x (2 threads) to 1.31x (1
  thread) (``bench/train_step.py``); the synthetic recipe trained under bf16 ended within the seed spread
  of float32 with three seeds each (``studies/configs/precision_bf16.yaml``). Where other jobs
  oversubscribe the cores, the bf16 training step can be slower than float32's (oneDNN's bf16 weight-
  gradient convolutions wait on their threads): ``run.amp: false`` trains in float32.

A start-up probe (time one convolution both ways) was considered and not taken: on a shared machine a
probe of a few hundred milliseconds is as noisy as the difference it would measure, it would make the
same command pick different arithmetic from run to run, and the instruction flags already separate the
CPUs where bf16 pays from those where it cannot.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from pathlib import Path

import torch
from torch import nn

log = logging.getLogger(__name__)

PRECISIONS = ("auto", "fp32", "bf16")
CPU_BF16_FLAGS = ("avx512_bf16", "amx_bf16")
CPUINFO = Path("/proc/cpuinfo")
# What ``auto`` picks on a CPU with native bf16, per task (a CPU without it always gets float32).
AUTO_BF16_CPU = {"inference": True, "training": True}
# The model methods that run the network (``MultiFrameSceneFlow``); ``with_precision`` wraps those present.
_NETWORK_METHODS = ("forward", "stream_step", "encode_frames")


def cpu_flags(cpuinfo: Path = CPUINFO) -> frozenset[str]:
    """The instruction-set flags of the first CPU listed in ``cpuinfo`` (empty where it is unreadable)."""
    try:
        text = Path(cpuinfo).read_text(encoding="ascii", errors="replace")
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):  # x86 / ARM spelling
            return frozenset(value.split())
    return frozenset()


def cpu_supports_bf16(cpuinfo: Path = CPUINFO) -> bool:
    """True when the CPU computes bf16 dot products natively and torch has oneDNN to use them."""
    return torch.backends.mkldnn.is_available() and bool(cpu_flags(cpuinfo) & set(CPU_BF16_FLAGS))


def device_supports_bf16(device: torch.device) -> bool:
    """Native bf16 on ``device``: ``torch.cuda.is_bf16_supported()`` on CUDA, the CPU flags on the CPU."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return cpu_supports_bf16()
    return False


def resolve_precision(choice: str, device: torch.device, *, task: str) -> str:
    """``"fp32"`` or ``"bf16"`` for ``choice`` (auto | fp32 | bf16) on ``device``; ``task``: inference |
    training (what ``auto`` picks on a CPU, ``AUTO_BF16_CPU``)."""
    if choice not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {choice!r}")
    if task not in AUTO_BF16_CPU:
        raise ValueError(f"task must be one of {sorted(AUTO_BF16_CPU)}, got {task!r}")
    native = device_supports_bf16(device)
    if choice == "bf16" and not native:
        log.warning("bf16 requested on %s, which has no native bf16 arithmetic: it is emulated and "
                    "likely slower than fp32", device)
    if choice != "auto":
        return choice
    if not native:
        return "fp32"
    return "bf16" if device.type == "cuda" or AUTO_BF16_CPU[task] else "fp32"


def autocast(device: torch.device, precision: str):
    """bf16 autocast on ``device`` for ``"bf16"`` (no GradScaler needed for bf16), nothing for ``"fp32"``."""
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    if precision == "fp32":
        return contextlib.nullcontext()
    raise ValueError(f"precision must be fp32 or bf16 here, got {precision!r}")


def with_precision(model: nn.Module, device: torch.device, precision: str) -> nn.Module:
    """``model`` with its network methods (``forward``, ``stream_step``, ``encode_frames``) run under
    ``autocast(device, precision)``; records ``model.precision``. Only the network's own calls are
    covered: what the caller computes from its float32 outputs (resizing, depth, metrics) stays float32,
    which a caller-wide autocast would not guarantee (it also casts the callers' matrix products).

    Under bf16 the weights are also put in the channels-last memory format, so that the feature maps
    follow (oneDNN's bf16 convolutions run on channels-last data without reordering it; 1.1x on the
    AVX-512 EPYC, ``bench/model.py``'s bf16 / bf16-contiguous columns). fp32 keeps the layout its
    results were pinned in."""
    model.precision = precision
    if precision == "fp32":
        return model
    autocast(device, precision)  # rejects anything but fp32 / bf16 before wrapping
    model.to(memory_format=torch.channels_last)
    for name in _NETWORK_METHODS:
        method = getattr(model, name, None)
        if method is not None:
            setattr(model, name, _under_autocast(method, device))
    return model


def _under_autocast(method, device: torch.device):
    @functools.wraps(method)
    def run(*args, **kwargs):
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16):
            return method(*args, **kwargs)

    return run
