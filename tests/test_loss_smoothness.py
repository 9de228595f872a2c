"""Edge-aware second-order smoothness."""

import math

import torch

from mmsf.losses.smoothness import edge_aware_smoothness, image_gradients, robust_l1

FLOOR = math.sqrt(1e-6)  # robust L1 of a zero second derivative


def _grid(h, w):
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                          indexing="ij")
    return u[None, None], v[None, None]


def test_linear_ramp_has_only_the_robust_floor():
    u, v = _grid(10, 14)
    flat = torch.full((1, 3, 10, 14), 0.5)
    ramp = 0.3 * u - 0.7 * v + 2.0
    loss = edge_aware_smoothness(field=ramp, image=flat)
    assert math.isclose(loss.item(), FLOOR, rel_tol=1e-3)


def test_parabola_gives_known_constant():
    u, v = _grid(9, 12)
    flat = torch.full((1, 3, 9, 12), 0.2)
    a = 0.25
    field = a * u * u  # d2/dx2 = 2a everywhere, d2/dy2 = 0
    expected = (math.sqrt((2 * a) ** 2 + 1e-6) + FLOOR) / 2
    assert math.isclose(edge_aware_smoothness(field=field, image=flat).item(), expected, rel_tol=1e-5)
    # with a point norm n = 2 everywhere the value halves
    norm = torch.full((1, 1, 9, 12), 2.0)
    got = edge_aware_smoothness(field=field, image=flat, norm=norm).item()
    assert math.isclose(got, expected / 2, rel_tol=1e-5)


def test_image_edges_down_weight_with_beta_150_and_stride_2():
    u, _ = _grid(8, 12)
    field = 0.25 * u * u
    image = (u >= 6).float().expand(1, 3, 8, 12)  # a vertical step edge between columns 5 and 6
    loss = edge_aware_smoothness(field=field, image=image)
    # stride-2 gradient |I(x+1) - I(x-1)| = 1 at the output columns centred on x = 5 and x = 6
    w = torch.ones(10)
    w[4:6] = math.exp(-150.0)  # output column j is centred on x = j + 1
    term_x = (w * math.sqrt(0.5**2 + 1e-6)).mean().item()
    assert math.isclose(loss.item(), (term_x + FLOOR) / 2, rel_tol=1e-5)


def test_gradients_finite_at_zero_and_helpers():
    field = torch.zeros(1, 1, 6, 6, requires_grad=True)
    loss = edge_aware_smoothness(field=field, image=torch.zeros(1, 3, 6, 6))
    (grad,) = torch.autograd.grad(loss, field)
    assert torch.isfinite(grad).all()
    gy, gx = image_gradients(torch.arange(12.0).reshape(1, 1, 3, 4), stride=2)
    assert gy.shape == (1, 1, 1, 4) and torch.all(gy == 8) and gx.shape == (1, 1, 3, 2) and torch.all(gx == 2)
    assert math.isclose(robust_l1(torch.tensor(0.0)).item(), FLOOR, rel_tol=1e-6)
