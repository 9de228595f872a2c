"""Per-pair least-squares fit of the disparity scale for training in the wild (Multi-Mono-SF
supplementary, "Self-Supervised Learning in the Wild", eq. 15: d_actual = a_scale * d_norm + b_scale;
released losses.py ``compute_disparity_scale``).

``fit_disparity_scale`` fits, for every row (one stereo pair), the line y = a x + b through the valid
pixels by ordinary least squares, x = the network's normalised disparity, y = a pseudo disparity (the
horizontal part of the network's own left -> right optical flow, ``mmsf.wild.pseudo_disparity``). Pure
function of tensors, computed in float64 and without gradient (the released code detaches a and b too).

Differences from the released code (docs/deviations.md): one (a, b) per stereo pair instead of one for
the whole batch (released: "batch-wise implementation is not ready yet"); and degenerate inputs get a
defined answer instead of a division by zero: fewer than ``min_pixels`` valid pixels, a constant x
(zero variance) or a non-positive slope (a mirrored, unusable disparity) fall back to the scale-only
fit a = mean(y) / mean(x), b = 0, and to a = 1, b = 0 when even that is undefined or not positive.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

MIN_PIXELS = 64  # fewer valid pixels than this: the line is not trusted (fallback)
REL_VARIANCE_EPS = 1e-10  # var(x) <= eps * mean(x)^2 (or exactly 0): x is constant (fallback)


@dataclass(frozen=True)
class DisparityFit:
    """Per row: ``a``, ``b`` (N,) in the units of y per unit of x (b in y's units), ``pixels`` (N,) the
    valid pixels used, ``fallback`` (N,) bool where a degenerate input got the fallback."""

    a: torch.Tensor
    b: torch.Tensor
    pixels: torch.Tensor
    fallback: torch.Tensor


@torch.no_grad()
def fit_disparity_scale(x: torch.Tensor, y: torch.Tensor, valid: torch.Tensor, *,
                        min_pixels: int = MIN_PIXELS) -> DisparityFit:
    """Least-squares ``y ~ a x + b`` per row over ``valid`` pixels.

    x, y: ``(N, ...)`` (flattened per row), valid: bool of the same shape. Non-finite x or y count as
    invalid. Returns ``DisparityFit`` with float tensors in x's dtype on x's device.
    """
    if x.shape != y.shape or x.shape != valid.shape or x.ndim < 1:
        raise ValueError(f"fit_disparity_scale: x, y and valid must have one shape (N, ...), got "
                         f"{tuple(x.shape)}, {tuple(y.shape)}, {tuple(valid.shape)}")
    if min_pixels < 2:
        raise ValueError(f"fit_disparity_scale: min_pixels must be >= 2 (a line needs two points), "
                         f"got {min_pixels}")
    n_rows = x.shape[0]
    xd, yd = x.reshape(n_rows, -1).double(), y.reshape(n_rows, -1).double()
    m = valid.reshape(n_rows, -1).bool() & torch.isfinite(xd) & torch.isfinite(yd)
    w = m.double()
    xd, yd = torch.where(m, xd, 0.0), torch.where(m, yd, 0.0)
    n = w.sum(dim=1)
    safe_n = n.clamp(min=1.0)
    mx, my = (w * xd).sum(1) / safe_n, (w * yd).sum(1) / safe_n
    dx, dy = (xd - mx[:, None]) * w, (yd - my[:, None]) * w
    sxx, sxy = (dx * dx).sum(1), (dx * dy).sum(1)
    line_ok = (n >= min_pixels) & (sxx > REL_VARIANCE_EPS * mx * mx * safe_n) & (sxx > 0)
    a_line = sxy / torch.where(line_ok, sxx, 1.0)
    line_ok &= a_line > 0
    b_line = my - a_line * mx
    # Scale-only fallback: the ratio of the means (a line through the origin through the centroid).
    ratio_ok = (n > 0) & (mx > 0) & (my > 0)
    a_ratio = torch.where(ratio_ok, my / torch.where(ratio_ok, mx, 1.0), 1.0)
    a = torch.where(line_ok, a_line, a_ratio)
    b = torch.where(line_ok, b_line, torch.zeros_like(b_line))
    return DisparityFit(a=a.to(x.dtype), b=b.to(x.dtype), pixels=n.to(torch.int64), fallback=~line_ok)


@torch.no_grad()
def fit_disparity_ratio(x: torch.Tensor, y: torch.Tensor, valid: torch.Tensor, *,
                        min_pixels: int = MIN_PIXELS) -> DisparityFit:
    """Scale-only fit ``y ~ a x`` per row (b = 0): a = exp(median(log y - log x)) over the valid pixels
    where both are positive (the median scaling of monocular depth evaluation, applied to disparity).

    Not in the paper (``loss.disparity_fit_mode: ratio``, docs/deviations.md): when x is a noisy
    estimate of y, the least-squares slope is attenuated towards 0 and the intercept takes up the rest
    (regression dilution), and the disparity term then stretches x by 1 / a about that intercept; a
    median ratio has no intercept to absorb and does not shrink with the noise. Rows with fewer than
    ``min_pixels`` usable pixels fall back to a = 1 (``fallback`` True).
    """
    if x.shape != y.shape or x.shape != valid.shape or x.ndim < 1:
        raise ValueError(f"fit_disparity_ratio: x, y and valid must have one shape (N, ...), got "
                         f"{tuple(x.shape)}, {tuple(y.shape)}, {tuple(valid.shape)}")
    if min_pixels < 1:
        raise ValueError(f"fit_disparity_ratio: min_pixels must be >= 1, got {min_pixels}")
    n_rows = x.shape[0]
    xd, yd = x.reshape(n_rows, -1).double(), y.reshape(n_rows, -1).double()
    m = valid.reshape(n_rows, -1).bool() & torch.isfinite(xd) & torch.isfinite(yd) & (xd > 0) & (yd > 0)
    a, pixels = torch.ones(n_rows, dtype=torch.float64, device=x.device), m.sum(dim=1)
    for row in range(n_rows):  # medians of ragged rows (a handful of stereo pairs per step)
        if pixels[row] >= min_pixels:
            a[row] = torch.exp(torch.median(torch.log(yd[row, m[row]]) - torch.log(xd[row, m[row]])))
    ok = pixels >= min_pixels
    return DisparityFit(a=a.to(x.dtype), b=torch.zeros_like(a, dtype=x.dtype), pixels=pixels.to(torch.int64),
                        fallback=~ok)


SEARCH_LOG2_RANGE = 3.0  # a in [1/8, 8]: web stereo's disparity scale against the normalised one
SEARCH_STEPS = 25  # grid points, 2^(1/4) apart


@torch.no_grad()
def search_disparity_scale(loss_at: Callable[[torch.Tensor], torch.Tensor], num_rows: int, *,
                           device: torch.device | str = "cpu", log2_range: float = SEARCH_LOG2_RANGE,
                           steps: int = SEARCH_STEPS) -> DisparityFit:
    """Scale-only fit (b = 0) per row by a 1-D search: the a that minimises ``loss_at(a)`` (``(N,)`` ->
    ``(N,)`` loss per row) over the log grid 2^[-log2_range, log2_range] of ``steps`` points, refined by
    the parabola through the best point and its two neighbours in log a.

    Not in the paper (``loss.disparity_fit_mode: search``, docs/deviations.md): the supplementary fits a
    and b against a pseudo disparity; this takes a from the disparity term itself, so the term is at its
    own optimum along the scale and trains only the shape of the normalised disparity. Rows whose best
    point is an end of the grid (the optimum may lie outside it) or whose losses are all non-finite keep
    that end or a = 1 and are marked ``fallback``; ``pixels`` is 0 (no pixel selection).
    """
    if steps < 3 or log2_range <= 0:
        raise ValueError(f"search_disparity_scale: need steps >= 3 and log2_range > 0, got {steps}, "
                         f"{log2_range}")
    logs = torch.linspace(-log2_range, log2_range, steps, dtype=torch.float64, device=device)
    rows = []
    for log_a in logs:
        loss = torch.as_tensor(loss_at(torch.full((num_rows,), float(2.0**log_a), device=device)))
        if loss.shape != (num_rows,):
            raise ValueError(f"search_disparity_scale: loss_at must return ({num_rows},), got "
                             f"{tuple(loss.shape)}")
        rows.append(loss.double().to(device))
    losses = torch.stack(rows, dim=1)  # (N, steps)
    finite = torch.isfinite(losses)
    losses = torch.where(finite, losses, torch.full_like(losses, float("inf")))
    best = losses.argmin(dim=1)
    log_a = logs[best]
    inner = (best > 0) & (best < steps - 1)
    lo, mid, hi = (losses.gather(1, (best + o).clamp(0, steps - 1)[:, None])[:, 0] for o in (-1, 0, 1))
    curvature = lo - 2 * mid + hi
    ok = inner & torch.isfinite(curvature) & (curvature > 0)
    offset = torch.where(ok, 0.5 * (lo - hi) / torch.where(ok, curvature, torch.ones_like(curvature)),
                         torch.zeros_like(curvature)).clamp(-0.5, 0.5)
    step = float(logs[1] - logs[0])
    a = 2.0 ** (log_a + offset * step)
    none = ~finite.any(dim=1)
    a = torch.where(none, torch.ones_like(a), a)
    pixels = torch.zeros(num_rows, dtype=torch.int64, device=device)
    return DisparityFit(a=a.float(), b=torch.zeros_like(a, dtype=torch.float32), pixels=pixels,
                        fallback=~inner | none)
