"""Native CPU kernels: the network's work outside its convolutions, and the census loss, in one pass each.

The pure-torch forms spend their time in thousands of tiny matrix products, copies, index arithmetic
and passes over the maps; ``cpu_kernels.cpp`` computes the same numbers directly (``bench/model.py``
times the network both ways, ``bench/train_step.py`` the training step). The network's kernels serve
only where no gradient is needed, on the CPU, in a network in evaluation mode (``network_mode``);
training (also its passes without autograd), ``torch.compile`` and CUDA keep the torch forms. The loss
and splat kernels with their own backward serve training (``autograd_usable``).

* ``cost_volume_leaky``: the cost volume (``mmsf.models.correlation``) with its LeakyReLU, summed over
  channels in float32 in a fixed order: equal to the torch form up to float32 rounding (it also reads
  bf16 features as float32, where the torch form multiplies in bf16 under autocast).
* ``splat``: the summation splat (``SplatTargets.splat``), every output element's contributions added
  in the scatter's order, each product rounded first: bit-identical to ``scatter_add_``; both
  directions' states and the validity x normaliser factor in one call.
* ``cosine_above``: the cosine validity mask of the state propagation (``mmsf.models.warping``).
* ``warp_bilinear``: ``warp_by_sceneflow``'s two ``grid_sample`` calls (features and ones-map) in one.
* ``splat_trainable``: the splat with gradients for the values and the weights (training's state
  propagation): the forward is ``splat``, the backward the scatter's gathers in one pass.
* ``census_mean``: the census distance of ``mmsf.losses.census`` with its gradient, without the torch
  form's (B, 49, H, W) intermediates: equal to it up to float32 rounding, ~40x faster forward and
  backward at 2x256x832.

The extension is compiled on first use (``torch.utils.cpp_extension``, g++ with ``-O3 -march=native``,
about 15 s on 2 cores) into torch's extension cache (``TORCH_EXTENSIONS_DIR``, default
``~/.cache/torch_extensions``), under a name that holds a hash of the source, the flags, torch's
version and the CPU's instruction flags, so that a cache shared between different machines (a cluster's
home directory) never hands one CPU another's binary. Where it cannot be built (no compiler, no ninja)
a warning says why once and the torch forms run. ``MMSF_CPU_KERNELS=0`` (or ``ENABLED = False``) turns
the kernels off.
"""

from __future__ import annotations

import contextlib
import contextvars
import fcntl
import functools
import hashlib
import logging
import os
import platform
import shutil
import time
from pathlib import Path

import torch

from mmsf.utils.precision import cpu_flags

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("cpu_kernels.cpp")
CFLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno")
FEATURE_DTYPES = (torch.float32, torch.bfloat16, torch.float16)  # what the cost volume reads
RADIUS = 4  # the cost volume's max displacement the kernel is written for (9x9 = 81 channels)
ENABLED = os.environ.get("MMSF_CPU_KERNELS", "1") != "0"
# Set by the network for the duration of its calls (``network_mode``): a network in training mode keeps
# the torch forms also in its passes without autograd, so a training run computes one arithmetic.
_NETWORK_TRAINING = contextvars.ContextVar("mmsf_network_training", default=False)
compiling = getattr(torch.compiler, "is_compiling", lambda: False)


def _build_name() -> str:
    key = "\n".join([SOURCE.read_text(encoding="utf-8"), " ".join(CFLAGS), torch.__version__,
                     platform.machine(), " ".join(sorted(cpu_flags()))])
    return "mmsf_cpu_" + hashlib.sha256(key.encode()).hexdigest()[:16]


@functools.cache
def _load() -> bool:
    """Build (once per machine) and load the extension; False, with a warning, where it cannot be."""
    from torch.utils import cpp_extension  # noqa: PLC0415 (heavy; only when a CPU forward first needs it)

    name = _build_name()
    if shutil.which("ninja") is None:  # torch runs `ninja` from PATH; pip's ninja may sit beside python
        with contextlib.suppress(ImportError):
            import ninja  # noqa: PLC0415

            os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
    start = time.perf_counter()
    try:
        build_dir = Path(cpp_extension._get_build_directory(name, verbose=False))
        with open(build_dir.parent / f"{name}.build-lock", "a") as guard:
            # torch's own build lock (a file in build_dir) outlives a build killed mid-way, and the next
            # build would wait for it forever; under this flock (gone with its holder) no other mmsf
            # process builds, so such a file is stale.
            fcntl.flock(guard, fcntl.LOCK_EX)
            (build_dir / "lock").unlink(missing_ok=True)
            cpp_extension.load(name=name, sources=[str(SOURCE)], extra_cflags=list(CFLAGS),
                               build_directory=str(build_dir), is_python_module=False, verbose=False)
    except Exception as err:  # noqa: BLE001 (any build failure means: run the torch forms)
        lines = str(err).strip().splitlines()
        errors = [line.strip() for line in lines if "error" in line.lower() and "Error building" not in line]
        reason = (errors or lines or [type(err).__name__])[0][:300]
        log.warning("mmsf: the native CPU kernels (%s) could not be built (%s); running the slower "
                    "pure-torch forms. Install a C++ compiler and ninja to use them, or set "
                    "MMSF_CPU_KERNELS=0 to silence this.", SOURCE.name, reason)
        return False
    seconds = time.perf_counter() - start
    if seconds > 2:
        log.info("mmsf: built the native CPU kernels in %.0f s (cached for later runs)", seconds)
    return True


@contextlib.contextmanager
def switched(enabled: bool):
    """Run a block with the kernels on or off (``ENABLED``), restoring the setting after it."""
    global ENABLED
    before, ENABLED = ENABLED, enabled
    try:
        yield
    finally:
        ENABLED = before


@contextlib.contextmanager
def network_mode(*, training: bool):
    """Mark a block as a network call in training (True) or evaluation mode (``nn.Module.training``)."""
    token = _NETWORK_TRAINING.set(training)
    try:
        yield
    finally:
        _NETWORK_TRAINING.reset(token)


def allowed() -> bool:
    """The kernels' global conditions: enabled, not inside a network in training mode, not being traced
    by ``torch.compile`` (a compiled graph keeps the torch forms, which inductor fuses itself)."""
    return ENABLED and not _NETWORK_TRAINING.get() and not compiling()


def usable(*tensors: torch.Tensor, dtypes: tuple[torch.dtype, ...] = (torch.float32,)) -> bool:
    """True where the kernels serve ``tensors``: all on the CPU in one of ``dtypes``, no gradient wanted,
    ``allowed()``, kernels built."""
    if not allowed() or any(t.device.type != "cpu" or t.dtype not in dtypes for t in tensors):
        return False
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return False
    return _load()


def autograd_usable(*tensors: torch.Tensor) -> bool:
    """True where the kernels with their own backward (``census_mean``, ``splat_trainable``) serve
    ``tensors``: all float32 on the CPU, enabled, not traced by ``torch.compile``, kernels built. Unlike
    the inference kernels they serve training: the census is computed only with its gradient, and the
    splat's forward is the scatter's bit for bit, so a training run still computes one arithmetic."""
    if not ENABLED or compiling() or any(t.device.type != "cpu" or t.dtype != torch.float32 for t in tensors):
        return False
    return _load()


class _CensusMean(torch.autograd.Function):
    @staticmethod
    def forward(ctx, gray1, gray2, visible, patch):
        mean, norm = torch.ops.mmsf_cpu.census_mean(gray1, gray2, visible, patch)
        ctx.save_for_backward(gray1, gray2, visible, norm)
        ctx.patch = patch
        ctx.mark_non_differentiable(norm)
        return mean, norm

    @staticmethod
    def backward(ctx, grad, _grad_norm):
        gray1, gray2, visible, norm = ctx.saved_tensors
        want1, want2 = ctx.needs_input_grad[:2]
        d1, d2 = torch.ops.mmsf_cpu.census_mean_backward(grad.contiguous(), gray1, gray2, visible, norm,
                                                         ctx.patch, want1, want2)
        return d1, d2, None, None


class _Splat(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values, index, weight):
        ctx.save_for_backward(values, index, weight)
        return torch.ops.mmsf_cpu.splat(values, index, weight, None)

    @staticmethod
    def backward(ctx, grad):
        values, index, weight = ctx.saved_tensors
        d_values, d_weight = torch.ops.mmsf_cpu.splat_backward(
            grad, values, index, weight, ctx.needs_input_grad[0], ctx.needs_input_grad[2])
        return d_values, None, None if d_weight is None else d_weight.reshape(weight.shape)


def splat_trainable(values: torch.Tensor, index: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``splat(values, index, weight)`` (``values (B, C, H, W)``, one target set per sample) with gradients
    for ``values`` and ``weight``: the forward bit-identical to ``scatter_add_``, the backward the same
    gathers as its backward, in one pass per block of pixels."""
    with torch.autocast("cpu", enabled=False):
        return _Splat.apply(values, index, weight)


def census_mean(gray1: torch.Tensor, gray2: torch.Tensor, visible: torch.Tensor | None,
                patch_size: int) -> torch.Tensor:
    """The census distance of ``mmsf.losses.census`` before its robust penalty: per pixel of float32
    gray images ``(B, 1, H, W)`` (mean(RGB) x 255) the mean Geman-McClure score of the two ternary
    signatures over the ``patch_size``-square neighbours (replicate-padded), weighted by ``visible (B, 1,
    H, W)`` of the neighbours (None: all count). Differentiable in both images, not in ``visible``."""
    if visible is not None and visible.requires_grad:
        raise ValueError("census_mean: the visibility must not require a gradient")
    with torch.autocast("cpu", enabled=False):
        mean, _ = _CensusMean.apply(gray1.contiguous(), gray2.contiguous(),
                                    None if visible is None else visible.contiguous(), int(patch_size))
    return mean


def cost_volume_leaky(feat1: torch.Tensor, feat2: torch.Tensor, negative_slope: float) -> torch.Tensor:
    """``leaky_relu(cost_volume(feat1, feat2, max_displacement=4))`` as float32 ``(B, 81, H, W)`` for
    ``feat1, feat2 (B, C, H, W)`` of any float dtype and layout."""
    with torch.autocast("cpu", enabled=False):
        return torch.ops.mmsf_cpu.cost_volume_leaky(feat1, feat2, float(negative_slope))


def splat(values: torch.Tensor, index: torch.Tensor, weight: torch.Tensor,
          scale: torch.Tensor | None = None) -> torch.Tensor:
    """Summation splat of float32 ``values (N, C, H, W)`` along ``index, weight (B, 4 H W)``
    (``SplatTargets``'), sample n along the targets of n % B, then times ``scale (B, 1, H, W)`` if given;
    in the values' layout. Bit-identical to ``scatter_add_`` followed by the multiply."""
    with torch.autocast("cpu", enabled=False):
        return torch.ops.mmsf_cpu.splat(values, index, weight, scale)


def cosine_above(a: torch.Tensor, b: torch.Tensor, threshold: float) -> torch.Tensor:
    """``(cos(a, b) over channels > threshold).float()`` ``(B, 1, H, W)`` for float32 ``a, b (B, C, H, W)``,
    cos = dot / (|a| |b| + 1e-8)."""
    return torch.ops.mmsf_cpu.cosine_above(a, b, float(threshold))


def warp_bilinear(x: torch.Tensor, coords: torch.Tensor, inside_threshold: float) -> torch.Tensor:
    """Backward warping of ``x (N, C, H, W)`` (any float dtype and layout) to float32 pixel ``coords
    (N, 2, H, W)``: ``grid_sample`` (bilinear, zeros, align_corners) times the mask where the in-image
    bilinear weight exceeds ``inside_threshold``; float32 in x's layout."""
    return torch.ops.mmsf_cpu.warp_bilinear(x, coords, float(inside_threshold))

