"""Cost volume and feature normalization (mmsf.models.correlation)."""

import torch

from mmsf.models.correlation import cost_volume, normalize_features


def brute_force_cost_volume(feat1, feat2, r):
    b, c, h, w = feat1.shape
    out = torch.zeros(b, (2 * r + 1) ** 2, h, w, dtype=feat1.dtype)
    for y in range(h):
        for x in range(w):
            for dy in range(-r, r + 1):
                for dx in range(-r, r + 1):
                    yy, xx = y + dy, x + dx
                    if 0 <= yy < h and 0 <= xx < w:
                        k = (dy + r) * (2 * r + 1) + (dx + r)
                        out[:, k, y, x] = (feat1[:, :, y, x] * feat2[:, :, yy, xx]).sum(1) / c
    return out


def test_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    f1 = torch.randn(2, 5, 6, 7, generator=g, dtype=torch.float64)
    f2 = torch.randn(2, 5, 6, 7, generator=g, dtype=torch.float64)
    for r in (1, 4):
        want = brute_force_cost_volume(f1, f2, r)
        for method in ("gemm", "shifts"):
            torch.testing.assert_close(cost_volume(f1, f2, max_displacement=r, method=method), want)


def test_gemm_blocks_wide_maps_exactly():
    g = torch.Generator().manual_seed(1)
    f1 = torch.randn(1, 3, 4, 75, generator=g, dtype=torch.float64)  # 10 column blocks of 8, the last partial
    f2 = torch.randn(1, 3, 4, 75, generator=g, dtype=torch.float64)
    torch.testing.assert_close(cost_volume(f1, f2, method="gemm"), cost_volume(f1, f2, method="shifts"))


def test_channel_order_dy_outer_dx_inner():
    r = 4
    f1 = torch.zeros(1, 1, 12, 12)
    f2 = torch.zeros(1, 1, 12, 12)
    f1[0, 0, 5, 5] = 1.0
    f2[0, 0, 5 + 3, 5 - 2] = 2.0  # dy = +3, dx = -2
    for method in ("gemm", "shifts"):
        vol = cost_volume(f1, f2, max_displacement=r, method=method)
        assert vol.shape == (1, 81, 12, 12)
        k = (3 + r) * 9 + (-2 + r)
        assert vol[0, k, 5, 5].item() == 2.0
        assert torch.count_nonzero(vol).item() == 1


def test_gradients_flow_to_both_inputs():
    f1 = torch.randn(1, 3, 5, 5, dtype=torch.float64, requires_grad=True)
    f2 = torch.randn(1, 3, 5, 5, dtype=torch.float64, requires_grad=True)
    for method in ("gemm", "shifts"):
        def fn(a, b, method=method):
            return cost_volume(a, b, max_displacement=2, method=method)

        assert torch.autograd.gradcheck(fn, (f1, f2))


def test_normalize_features_per_sample_unbiased():
    x = torch.randn(3, 4, 5, 6) * torch.tensor([1.0, 10.0, 0.1]).reshape(3, 1, 1, 1) + 7.0
    (n,) = normalize_features([x])
    flat = n.reshape(3, -1)
    torch.testing.assert_close(flat.mean(1), torch.zeros(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(flat.var(1, unbiased=True), torch.ones(3), atol=1e-5, rtol=0)
