"""The per-pair least-squares disparity scale fit of training in the wild (mmsf.wild.scale_fit)."""

import pytest
import torch

from mmsf.wild.scale_fit import fit_disparity_ratio, fit_disparity_scale


def _pairs(a, b, n=500, noise=0.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(len(a), n, generator=g) * 0.2 + 0.02
    y = torch.tensor(a)[:, None] * x + torch.tensor(b)[:, None]
    return x, y + noise * torch.randn(y.shape, generator=g)


def test_recovers_known_scale_and_offset_per_pair():
    a, b = [0.3, 1.0, 2.5, 0.07], [0.01, -0.005, 0.0, 0.002]
    x, y = _pairs(a, b)
    fit = fit_disparity_scale(x, y, torch.ones_like(x, dtype=torch.bool))
    assert torch.allclose(fit.a, torch.tensor(a), atol=1e-5)
    assert torch.allclose(fit.b, torch.tensor(b), atol=1e-6)
    assert not fit.fallback.any()
    assert fit.pixels.tolist() == [500] * 4


def test_noisy_pairs_and_outliers_outside_the_mask():
    a, b = [0.5, 1.7], [0.004, -0.01]
    x, y = _pairs(a, b, noise=1e-3, seed=1)
    valid = torch.ones_like(x, dtype=torch.bool)
    y[:, :50], valid[:, :50] = 10.0, False  # gross outliers, masked out
    x[1, 60] = float("nan")  # a non-finite input counts as invalid even where valid says True
    fit = fit_disparity_scale(x, y, valid)
    assert torch.allclose(fit.a, torch.tensor(a), atol=0.03)
    assert torch.allclose(fit.b, torch.tensor(b), atol=0.005)
    assert fit.pixels.tolist() == [450, 449]


def test_image_shaped_input_is_flattened_per_row():
    x, y = _pairs([2.0, 0.5], [0.01, 0.0], n=64)
    valid = torch.ones(2, 1, 8, 8, dtype=torch.bool)
    fit = fit_disparity_scale(x.reshape(2, 1, 8, 8), y.reshape(2, 1, 8, 8), valid)
    assert torch.allclose(fit.a, torch.tensor([2.0, 0.5]), atol=1e-5)


def test_degenerate_inputs_fall_back():
    x, y = _pairs([1.2, 1.2, 1.2, 1.2, 1.2], [0.0] * 5, n=200)
    valid = torch.ones_like(x, dtype=torch.bool)
    valid[0] = False  # no valid pixel: a = 1, b = 0
    valid[1, 10:] = False  # 10 pixels < min_pixels: scale-only fit through the centroid
    x[2] = 0.1  # constant x: the slope is undefined -> ratio of the means
    y[2] = 0.25
    y[3] = -y[3]  # negative slope (mirrored disparity): ratio undefined too (mean y < 0) -> a = 1
    fit = fit_disparity_scale(x, y, valid, min_pixels=64)
    assert fit.fallback.tolist() == [True, True, True, True, False]
    assert fit.a[0] == 1.0 and fit.b[0] == 0.0
    assert fit.a[1] == pytest.approx(float(y[1, :10].mean() / x[1, :10].mean()), rel=1e-5) and fit.b[1] == 0
    assert fit.a[2] == pytest.approx(2.5, rel=1e-5) and fit.b[2] == 0.0
    assert fit.a[3] == 1.0 and fit.b[3] == 0.0
    assert fit.a[4] == pytest.approx(1.2, rel=1e-5)
    assert torch.isfinite(fit.a).all() and torch.isfinite(fit.b).all()


def test_shape_errors_name_the_inputs():
    with pytest.raises(ValueError, match="one shape"):
        fit_disparity_scale(torch.ones(2, 3), torch.ones(2, 4), torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="min_pixels"):
        fit_disparity_scale(torch.ones(2, 3), torch.ones(2, 3), torch.ones(2, 3, dtype=torch.bool),
                            min_pixels=1)


def test_ratio_fit_recovers_the_scale_where_least_squares_is_diluted():
    # x a noisy estimate of the pseudo disparity y = 1.8 x_true: the least-squares slope shrinks and an
    # intercept appears (regression dilution); the median ratio stays at the scale, b = 0
    g = torch.Generator().manual_seed(3)
    x_true = torch.rand(2, 4000, generator=g) * 0.03 + 0.005
    x = x_true * torch.exp(0.4 * torch.randn(x_true.shape, generator=g))
    y = torch.tensor([[1.8], [0.6]]) * x_true
    valid = torch.ones_like(x, dtype=torch.bool)
    line = fit_disparity_scale(x, y, valid)
    ratio = fit_disparity_ratio(x, y, valid)
    assert (line.a < torch.tensor([1.8, 0.6]) * 0.8).all() and (line.b > 0).all()
    assert torch.allclose(ratio.a, torch.tensor([1.8, 0.6]), rtol=0.05)
    assert torch.equal(ratio.b, torch.zeros(2)) and not ratio.fallback.any()


def test_ratio_fit_uses_only_valid_positive_pixels_and_falls_back_to_one():
    x = torch.full((3, 100), 0.01)
    y = x * 2.0
    valid = torch.ones_like(x, dtype=torch.bool)
    y[0, :40], valid[0, 40:60] = -5.0, False  # non-positive and masked pixels are not used
    x[0, 60:70] = 0.0
    valid[1] = False  # no pixel: a = 1, flagged
    y[2, :] = 0.0  # no positive pseudo disparity: a = 1, flagged
    fit = fit_disparity_ratio(x, y, valid, min_pixels=10)
    assert torch.allclose(fit.a, torch.tensor([2.0, 1.0, 1.0]))
    assert fit.fallback.tolist() == [False, True, True]
    assert fit.pixels.tolist() == [30, 0, 0]
    with pytest.raises(ValueError, match="x, y and valid"):
        fit_disparity_ratio(torch.ones(2, 3), torch.ones(2, 4), torch.ones(2, 3, dtype=torch.bool))
