"""Edge-aware second-order smoothness (paper supp. eq. 9 and 14; released losses.py,
Loss_SceneFlow_SelfSup_Multi).

``smooth(X; I; n) = [mean(w_x * rho(X_xx) / n) + mean(w_y * rho(X_yy) / n)] / 2`` with

* ``w_x = exp(-beta * mean_c |I(x+1) - I(x-1)|)`` (stride-2 central difference, images in [0, 1]),
  ``w_y`` likewise vertically, beta = 150,
* ``X_xx``, ``X_yy``: second derivatives by repeated forward differences (so they align with the
  stride-2 image gradients centred on the same pixel),
* ``rho(z) = sqrt(z^2 + 1e-6)`` (robust L1, differentiable at 0),
* ``n``: the 3D point norm (scene-flow smoothness) cropped to the interior; ``None`` for disparity.
"""

from __future__ import annotations

import torch

SMOOTH_BETA = 150.0
ROBUST_L1_EPS = 1e-6
NORM_EPS = 1e-8


def robust_l1(z: torch.Tensor, *, eps: float = ROBUST_L1_EPS) -> torch.Tensor:
    """sqrt(z^2 + eps), elementwise."""
    return torch.sqrt(z * z + eps)


def image_gradients(x: torch.Tensor, *, stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward differences of ``(B, C, H, W)`` at ``stride``: (d/dy ``(B,C,H-s,W)``, d/dx ``(B,C,H,W-s)``)."""
    return x[:, :, stride:, :] - x[:, :, :-stride, :], x[:, :, :, stride:] - x[:, :, :, :-stride]


def edge_aware_smoothness(
    *,
    field: torch.Tensor,
    image: torch.Tensor,
    beta: float = SMOOTH_BETA,
    norm: torch.Tensor | None = None,
) -> torch.Tensor:
    """Edge-aware 2nd-order smoothness of ``field`` ``(B, C, H, W)`` guided by ``image`` ``(B, 3, H, W)``.

    norm: optional ``(B, 1, H, W)`` divisor (3D point norm); returns a scalar.
    """
    if field.ndim != 4 or image.ndim != 4 or field.shape[-2:] != image.shape[-2:]:
        raise ValueError(
            f"smoothness: field and image must be (B, C, H, W) of one size, got {tuple(field.shape)} "
            f"and {tuple(image.shape)}"
        )
    if field.shape[-2] < 3 or field.shape[-1] < 3:
        raise ValueError(f"smoothness: needs at least 3x3 pixels, got {tuple(field.shape)}")
    image_gy, image_gx = image_gradients(image, stride=2)
    weight_x = torch.exp(-beta * image_gx.abs().mean(dim=1, keepdim=True))
    weight_y = torch.exp(-beta * image_gy.abs().mean(dim=1, keepdim=True))
    field_gy, field_gx = image_gradients(field)
    field_gyy, _ = image_gradients(field_gy)
    _, field_gxx = image_gradients(field_gx)
    term_x = weight_x * robust_l1(field_gxx)
    term_y = weight_y * robust_l1(field_gyy)
    if norm is not None:
        term_x = term_x / (norm[:, :, :, 1:-1] + NORM_EPS)
        term_y = term_y / (norm[:, :, 1:-1, :] + NORM_EPS)
    return (term_x.mean() + term_y.mean()) / 2.0
