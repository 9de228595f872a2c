"""Ternary census losses: signatures, Geman-McClure, occlusion awareness, gradients."""

import math

import torch

from mmsf.losses.census import (
    census_loss,
    geman_mcclure,
    neighbourhood,
    occlusion_aware_census_loss,
    ternary_transform,
    zero_border,
)

FLOOR = 0.01**0.4  # robust penalty of a zero census distance


def _image(seed: int, h: int = 20, w: int = 24) -> torch.Tensor:
    return torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(seed))


def test_identical_images_give_the_zero_distance_floor():
    img = _image(0)
    mask = torch.ones(1, 1, 20, 24, dtype=torch.bool)
    for loss_fn in (occlusion_aware_census_loss, census_loss):
        loss = loss_fn(image=img, reconstructed=img.clone(), mask=mask)
        assert math.isclose(loss.item(), FLOOR, rel_tol=1e-6)


def test_census_signature_matches_brute_force_on_3x3():
    img = torch.tensor([[10.0, 20.0, 30.0], [40.0, 50.0, 60.0], [70.0, 80.0, 200.0]]) / 255.0
    image = img.expand(1, 3, 3, 3)  # gray = the same value in every channel
    sig = ternary_transform(image, patch_size=3)
    gray = img * 255.0
    for i in range(3):
        for j in range(3):
            for k in range(9):
                di, dj = k // 3 - 1, k % 3 - 1
                ni, nj = min(max(i + di, 0), 2), min(max(j + dj, 0), 2)  # replicate padding
                diff = gray[ni, nj] - gray[i, j]
                expected = diff / math.sqrt(diff.item() ** 2 + 0.81)
                assert math.isclose(sig[0, k, i, j].item(), expected.item(), rel_tol=1e-5, abs_tol=1e-6)
    # centre pixel, neighbour (+1,+1): 200-50 = 150 -> 150/sqrt(150^2+0.81)
    assert math.isclose(sig[0, 8, 1, 1].item(), 150 / math.sqrt(150**2 + 0.81), rel_tol=1e-6)


def test_geman_mcclure_values():
    t1, t2 = torch.tensor([0.0, 1.0, -1.0, 0.3]), torch.tensor([0.0, 0.0, 1.0, 0.3])
    expected = [0.0, 1.0 / 1.1, 4.0 / 4.1, 0.0]
    got = geman_mcclure(t1, t2)
    for g, e in zip(got.tolist(), expected):
        assert math.isclose(g, e, rel_tol=1e-6, abs_tol=1e-9)


def test_occ_census_matches_brute_force_loop():
    h, w, p = 9, 10, 3
    img1, img2 = _image(1, h, w), _image(2, h, w)
    mask = torch.rand(1, 1, h, w, generator=torch.Generator().manual_seed(3)) > 0.3
    loss = occlusion_aware_census_loss(image=img1, reconstructed=img2, mask=mask, patch_size=p, border=1)
    g1, g2 = img1.mean(1)[0] * 255, img2.mean(1)[0] * 255
    m = mask[0, 0].float()

    def t(g, i, j, ni, nj):
        d = (g[ni, nj] - g[i, j]).item()
        return d / math.sqrt(d * d + 0.81)

    num, den = 0.0, 0.0
    for i in range(1, h - 1):  # border 1 ignored
        for j in range(1, w - 1):
            if not mask[0, 0, i, j]:
                continue
            s, c = 0.0, 0.0
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    ni, nj = i + di, j + dj
                    diff = t(g1, i, j, ni, nj) - t(g2, i, j, ni, nj)
                    s += m[ni, nj].item() * diff * diff / (diff * diff + 0.1)
                    c += m[ni, nj].item()
            num += (abs(s / (c + 1e-8)) + 0.01) ** 0.4
            den += 1
    assert math.isclose(loss.item(), num / den, rel_tol=1e-4)


def test_occluded_patch_is_ignored_by_occ_census_only():
    img = _image(4, 24, 32)
    recon = img + 0.02 * torch.randn(img.shape, generator=torch.Generator().manual_seed(5))
    mask = torch.ones(1, 1, 24, 32, dtype=torch.bool)
    mask[..., 8:16, 10:20] = False
    garbage = recon.clone()
    garbage[..., 8:16, 10:20] = torch.rand(1, 3, 8, 10, generator=torch.Generator().manual_seed(6))
    occ_a = occlusion_aware_census_loss(image=img, reconstructed=recon, mask=mask)
    occ_b = occlusion_aware_census_loss(image=img, reconstructed=garbage, mask=mask)
    std_a = census_loss(image=img, reconstructed=recon, mask=mask)
    std_b = census_loss(image=img, reconstructed=garbage, mask=mask)
    assert torch.allclose(occ_a, occ_b, rtol=0, atol=1e-7)
    assert std_b > std_a + 1e-3


def test_occ_and_standard_agree_for_all_visible_mask():
    img1, img2 = _image(7), _image(8)
    mask = torch.ones(1, 1, 20, 24, dtype=torch.bool)
    a = occlusion_aware_census_loss(image=img1, reconstructed=img2, mask=mask)
    b = census_loss(image=img1, reconstructed=img2, mask=mask)
    assert torch.allclose(a, b, atol=1e-6)


def test_mask_is_not_modified_and_border_is_ignored():
    img1, img2 = _image(9), _image(10)
    mask = torch.ones(1, 1, 20, 24, dtype=torch.bool)
    before = mask.clone()
    occlusion_aware_census_loss(image=img1, reconstructed=img2, mask=mask, border=3)
    assert torch.equal(mask, before)
    frame_only = ~zero_border(mask, 3)  # visible only within 3 px of the edge
    for loss_fn in (occlusion_aware_census_loss, census_loss):
        assert loss_fn(image=img1, reconstructed=img2, mask=frame_only, border=3).item() == 0.0
        assert loss_fn(image=img1, reconstructed=img2, mask=frame_only, border=0).item() > FLOOR
    assert zero_border(mask, 3)[0, 0, :3].sum() == 0 and zero_border(mask, 3)[0, 0, 3:-3, 3:-3].all()


def test_gradients_are_finite_even_at_zero_difference():
    img = _image(11)
    for recon_init in (img.clone(), _image(12)):
        recon = recon_init.clone().requires_grad_(True)
        mask = torch.ones(1, 1, 20, 24)
        for loss_fn in (occlusion_aware_census_loss, census_loss):
            (grad,) = torch.autograd.grad(loss_fn(image=img, reconstructed=recon, mask=mask), recon)
            assert torch.isfinite(grad).all()


def test_neighbourhood_channel_order():
    x = torch.arange(25.0).reshape(1, 1, 5, 5)
    nb = neighbourhood(x, patch_size=3)
    assert nb[0, 0, 2, 2] == x[0, 0, 1, 1] and nb[0, 4, 2, 2] == x[0, 0, 2, 2]
    assert nb[0, 5, 2, 2] == x[0, 0, 2, 3] and nb[0, 8, 2, 2] == x[0, 0, 3, 3]
