"""Ternary census photometric losses (paper §3.3, eq. 4-6; released losses.py, TernaryCensusLoss_OccAware).

Both losses compare a reference image with a reconstruction of it through continuous 7x7 census
signatures:

* ``T(I, p, y) = (I(p+y) - I(p)) / sqrt((I(p+y) - I(p))^2 + sigma_T^2)`` on gray = mean(RGB) * 255
  (eq. 5, sigma_T = 0.9),
* ``f_G(t1, t2) = (t1 - t2)^2 / ((t1 - t2)^2 + sigma_G)`` (Geman-McClure, eq. 6, sigma_G = 0.1),
* per pixel the mean of f_G over the patch, then the robust ``(|x| + 0.01)^0.4`` of the released code,
* a masked mean over visible pixels whose ``border``-pixel frame is ignored.

``occlusion_aware_census_loss`` (eq. 4) averages f_G only over *visible* neighbours; the standard
``census_loss`` averages over all 49 neighbours ("Hamming distance divided by the number of pixels",
paper Fig. 3b). With an all-visible mask the two are identical.

Unlike the released class, no function here writes into the mask it is given; the released in-place
border zeroing (and how it leaks into other terms) is reproduced in ``selfsup.py`` on request.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mmsf.ops import cpu_kernels

SIGMA_T = 0.9
SIGMA_G = 0.1
ROBUST_EPS = 0.01
ROBUST_Q = 0.4
MASK_EPS = 1e-8


def check_image_pair(image: torch.Tensor, reconstructed: torch.Tensor, mask: torch.Tensor) -> None:
    if image.ndim != 4 or image.shape != reconstructed.shape:
        raise ValueError(
            f"census: image and reconstruction must both be (B, C, H, W) of one shape, got "
            f"{tuple(image.shape)} and {tuple(reconstructed.shape)}"
        )
    b, _, h, w = image.shape
    if tuple(mask.shape) != (b, 1, h, w):
        raise ValueError(f"census: mask must be {(b, 1, h, w)}, got {tuple(mask.shape)}")


def neighbourhood(x: torch.Tensor, *, patch_size: int = 7) -> torch.Tensor:
    """Values of the ``patch_size^2`` neighbours of every pixel, replicate-padded.

    x: ``(B, 1, H, W)`` -> ``(B, patch_size^2, H, W)``; channel k = offset (k // P - P//2, k % P - P//2),
    row-major, which is the order of the released identity-kernel convolution.
    """
    b, _, h, w = x.shape
    pad = patch_size // 2
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    return F.unfold(padded, kernel_size=patch_size).reshape(b, patch_size * patch_size, h, w)


def ternary_transform(image: torch.Tensor, *, patch_size: int = 7, sigma_t: float = SIGMA_T) -> torch.Tensor:
    """Continuous ternary census signature (eq. 5) of an image ``(B, C, H, W)`` in [0, 1].

    Returns ``(B, patch_size^2, H, W)``; intensities are mean(RGB) * 255 as in the released code.
    """
    gray = image.mean(dim=1, keepdim=True) * 255.0
    diff = neighbourhood(gray, patch_size=patch_size) - gray
    return diff / torch.sqrt(diff * diff + sigma_t * sigma_t)


def geman_mcclure(t1: torch.Tensor, t2: torch.Tensor, *, sigma_g: float = SIGMA_G) -> torch.Tensor:
    """Geman-McClure score of two ternary values (eq. 6): d^2 / (d^2 + sigma_g), elementwise."""
    d2 = (t1 - t2) ** 2
    return d2 / (d2 + sigma_g)


def robust_abs(x: torch.Tensor, *, eps: float = ROBUST_EPS, q: float = ROBUST_Q) -> torch.Tensor:
    """(|x| + eps)^q, the robust penalty of the released census loss."""
    return (x.abs() + eps) ** q


def zero_border(mask: torch.Tensor, border: int) -> torch.Tensor:
    """A copy of ``mask`` ``(B, 1, H, W)`` with a ``border``-pixel frame set to 0 (False)."""
    out = mask.clone()
    if border > 0:
        out[..., :border, :] = 0
        out[..., -border:, :] = 0
        out[..., :, :border] = 0
        out[..., :, -border:] = 0
    return out


def masked_mean(values: torch.Tensor, mask: torch.Tensor, *, eps: float = MASK_EPS) -> torch.Tensor:
    """sum(values * mask) / (sum(mask) + eps), pooled over the whole batch (released convention)."""
    m = mask.to(values.dtype)
    return (values * m).sum() / (m.sum() + eps)


def _census_distance(
    image: torch.Tensor, reconstructed: torch.Tensor, visible: torch.Tensor | None, patch_size: int
) -> torch.Tensor:
    """Per-pixel robust census distance ``(B, 1, H, W)``: the mean score over the neighbours, weighted by
    their ``visible (B, 1, H, W)`` (None: all 49 count), then ``robust_abs``.

    On the CPU in float32 the mean runs in one native pass with its own backward
    (``cpu_kernels.census_mean``: equal to this torch form up to float32 rounding, ~40x less time and no
    (B, 49, H, W) intermediates); elsewhere, or with ``MMSF_CPU_KERNELS=0``, in the torch form.
    """
    kernel_visible = [] if visible is None else [visible]
    if cpu_kernels.autograd_usable(image, reconstructed, *kernel_visible) and not any(
            v.requires_grad for v in kernel_visible):
        gray = [x.mean(dim=1, keepdim=True) * 255.0 for x in (image, reconstructed)]
        return robust_abs(cpu_kernels.census_mean(*gray, visible, patch_size))
    score = geman_mcclure(
        ternary_transform(image, patch_size=patch_size),
        ternary_transform(reconstructed, patch_size=patch_size),
    )
    if visible is None:
        weights = torch.ones(1, patch_size * patch_size, 1, 1, dtype=score.dtype, device=score.device)
    else:
        weights = neighbourhood(visible, patch_size=patch_size).to(score.dtype)
    mean = (score * weights).sum(dim=1, keepdim=True) / (weights.sum(dim=1, keepdim=True) + MASK_EPS)
    return robust_abs(mean)


def occlusion_aware_census_loss(
    *,
    image: torch.Tensor,
    reconstructed: torch.Tensor,
    mask: torch.Tensor,
    patch_size: int = 7,
    border: int = 3,
) -> torch.Tensor:
    """Occlusion-aware census loss (eq. 4): scalar.

    image: reference ``(B, 3, H, W)``; reconstructed: its reconstruction ``(B, 3, H, W)``;
    mask: visibility of the reference ``(B, 1, H, W)`` (bool or {0,1}; 1 = visible).
    Neighbours that are occluded in the reference do not count in a pixel's census distance.
    """
    check_image_pair(image, reconstructed, mask)
    visible = mask.to(image.dtype)
    dist = _census_distance(image, reconstructed, visible, patch_size)
    return masked_mean(dist, zero_border(visible, border))


def census_loss(
    *,
    image: torch.Tensor,
    reconstructed: torch.Tensor,
    mask: torch.Tensor,
    patch_size: int = 7,
    border: int = 3,
) -> torch.Tensor:
    """Standard ternary census loss (the paper's ablation baseline): scalar.

    Same arguments as ``occlusion_aware_census_loss``; every neighbour counts, the mask only selects
    which pixels enter the final mean.
    """
    check_image_pair(image, reconstructed, mask)
    dist = _census_distance(image, reconstructed, None, patch_size)
    return masked_mean(dist, zero_border(mask.to(image.dtype), border))
