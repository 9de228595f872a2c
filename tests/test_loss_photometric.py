"""Brightness + SSIM photometric loss (the ablation variant)."""

import math

import torch

from mmsf.losses.photometric import brightness_ssim_loss, ssim_distance


def test_identical_images_give_zero():
    img = torch.rand(2, 3, 12, 16, generator=torch.Generator().manual_seed(0))
    mask = torch.ones(2, 1, 12, 16, dtype=torch.bool)
    assert brightness_ssim_loss(image=img, reconstructed=img.clone(), mask=mask).item() < 1e-6


def test_known_value_for_constant_images():
    a, b, c1 = 0.6, 0.4, 0.01**2
    x = torch.full((1, 3, 10, 12), a, dtype=torch.float64)
    y = torch.full((1, 3, 10, 12), b, dtype=torch.float64)
    dist = (1 - (2 * a * b + c1) / (a * a + b * b + c1)) / 2  # sigma terms vanish for flat images
    mask = torch.ones(1, 1, 10, 12)
    interior = 0.15 * 3 * abs(a - b) + 0.85 * dist
    got = brightness_ssim_loss(image=x, reconstructed=y, mask=mask, border=3).item()
    assert math.isclose(got, interior, rel_tol=1e-5)
    # border 0: the 1-px frame has SSIM distance 0 (Self-Mono-SF pads it), so only L1 remains there
    n_all, n_in = 10 * 12, 8 * 10
    expected = (n_in * interior + (n_all - n_in) * 0.15 * 3 * abs(a - b)) / n_all
    got0 = brightness_ssim_loss(image=x, reconstructed=y, mask=mask, border=0).item()
    assert math.isclose(got0, expected, rel_tol=1e-5)
    assert ssim_distance(x, y)[0, 0, 0, 0].item() == 0.0


def test_masked_region_is_ignored_and_gradients_finite():
    img = torch.rand(1, 3, 16, 20, generator=torch.Generator().manual_seed(1))
    recon = (img + 0.05).requires_grad_(True)
    mask = torch.ones(1, 1, 16, 20, dtype=torch.bool)
    mask[..., :, 10:] = False
    garbage = recon.detach().clone()
    garbage[..., :, 12:] = 0.0  # 2 px beyond the masked edge: outside every visible 3x3 window
    a = brightness_ssim_loss(image=img, reconstructed=recon, mask=mask, border=0)
    b = brightness_ssim_loss(image=img, reconstructed=garbage, mask=mask, border=0)
    assert torch.allclose(a, b)
    (grad,) = torch.autograd.grad(a, recon)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
