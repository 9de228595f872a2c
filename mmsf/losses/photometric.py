"""Brightness + SSIM photometric loss (the paper's ablation, Table 5; as in Self-Mono-SF, released
visinf/self-mono-sf losses.py).

Per pixel: ``0.85 * SSIM_dist + 0.15 * L1`` with
* ``SSIM_dist = clamp((1 - SSIM) / 2, 0, 1)`` from 3x3 box statistics (C1 = 0.01^2, C2 = 0.03^2),
  zero on the 1-pixel frame where the unpadded 3x3 window does not fit (Self-Mono-SF),
* ``L1 = sum_c |I - I~|`` (an L1 norm over the colour channels, as Self-Mono-SF's elementwise L1),
averaged over channels, then a masked mean over visible pixels.

Same signature as the census losses so that ``SelfSupLossConfig.photometric`` selects among them.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mmsf.losses.census import check_image_pair, masked_mean, zero_border

SSIM_WEIGHT = 0.85
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def ssim_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel, per-channel SSIM distance ``clamp((1 - SSIM) / 2, 0, 1)``, ``(B, C, H, W)``.

    Statistics come from unpadded 3x3 box filters; the 1-pixel frame is set to 0 (Self-Mono-SF).
    """

    def box(t: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(t, kernel_size=3, stride=1)

    mu_x, mu_y = box(x), box(y)
    sigma_x = box(x * x) - mu_x * mu_x
    sigma_y = box(y * y) - mu_y * mu_y
    sigma_xy = box(x * y) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    dist = torch.clamp((1 - numerator / denominator) / 2, 0, 1)
    return F.pad(dist, (1, 1, 1, 1), mode="constant", value=0.0)


def brightness_ssim_loss(
    *,
    image: torch.Tensor,
    reconstructed: torch.Tensor,
    mask: torch.Tensor,
    border: int = 3,
    ssim_weight: float = SSIM_WEIGHT,
) -> torch.Tensor:
    """0.85 * SSIM(3x3) + 0.15 * L1 photometric loss: scalar.

    image, reconstructed: ``(B, 3, H, W)``; mask: visibility of ``image`` ``(B, 1, H, W)``.
    ``border``: pixels of the frame ignored. Self-Mono-SF ignores none; we ignore the same
    ``census_border`` frame as the census variants so that the ablation changes only the per-pixel
    photometric measure (a deliberate deviation, see docs/deviations.md).
    """
    check_image_pair(image, reconstructed, mask)
    l1 = (image - reconstructed).abs().sum(dim=1, keepdim=True)
    per_pixel = ((1.0 - ssim_weight) * l1 + ssim_weight * ssim_distance(image, reconstructed)).mean(
        dim=1, keepdim=True
    )
    return masked_mean(per_pixel, zero_border(mask.to(image.dtype), border))
