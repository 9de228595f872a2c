"""Softmax splatting (mmsf.ops.splatting) against a brute-force loop, identities and borders."""

import math

import pytest
import torch

from mmsf.ops.splatting import softsplat, splat_targets


def brute_force_splat(x, flow, mode, metric=None, eps=1e-7):
    """Per-pixel Python loop following the released CuPy kernel literally."""
    b, c, h, w = x.shape
    if mode == "average":
        x = torch.cat([x, torch.ones_like(x[:, :1])], 1)
    elif mode == "softmax":
        x = torch.cat([x * metric.exp(), metric.exp()], 1)
    out = torch.zeros_like(x)
    for n in range(b):
        for y in range(h):
            for xx in range(w):
                tx = xx + float(flow[n, 0, y, xx])
                ty = y + float(flow[n, 1, y, xx])
                x0, y0 = math.floor(tx), math.floor(ty)
                for cx, cy in ((x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)):
                    wgt = (1 - abs(tx - cx)) * (1 - abs(ty - cy))
                    if 0 <= cx < w and 0 <= cy < h:
                        out[n, :, cy, cx] += x[n, :, y, xx] * wgt
    if mode != "summation":
        out = out[:, :-1] / (out[:, -1:] + eps)
    return out


@pytest.mark.parametrize("mode", ["summation", "average", "softmax"])
def test_matches_brute_force_including_borders(mode):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 6, 7, generator=g, dtype=torch.float64)
    # Large flows push many contributions partly or fully outside the image.
    flow = torch.randn(2, 2, 6, 7, generator=g, dtype=torch.float64) * 3.0
    metric = torch.randn(2, 1, 6, 7, generator=g, dtype=torch.float64)
    got = softsplat(x, flow, mode=mode, metric=metric if mode == "softmax" else None)
    want = brute_force_splat(x, flow, mode, metric)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("mode", ["summation", "average", "softmax"])
def test_zero_flow_is_identity(mode):
    x = torch.randn(2, 4, 5, 9)
    metric = torch.randn(2, 1, 5, 9)
    out = softsplat(x, torch.zeros(2, 2, 5, 9), mode=mode, metric=metric)
    torch.testing.assert_close(out, x, rtol=1e-5, atol=1e-6)


def test_border_contributions_partial_kept_outside_dropped():
    x = torch.ones(1, 1, 3, 4)
    flow = torch.zeros(1, 2, 3, 4)
    flow[0, 0, 1, 3] = 0.25  # rightmost pixel moves a quarter pixel out: 0.75 stays
    flow[0, 0, 0, 0] = -5.0  # fully outside: dropped
    out = softsplat(x, flow, mode="summation")
    assert out[0, 0, 1, 3].item() == pytest.approx(0.75)
    assert out[0, 0, 0, 0].item() == pytest.approx(0.0)
    assert out.sum().item() == pytest.approx(12 - 1 - 0.25)


def test_softmax_nearer_wins_collision():
    x = torch.tensor([[[[1.0, 5.0]]]])
    flow = torch.tensor([[[[1.0, 0.0]], [[0.0, 0.0]]]])  # pixel 0 lands on pixel 1
    metric = torch.tensor([[[[10.0, -10.0]]]])  # pixel 0 is much nearer
    out = softsplat(x, flow, mode="softmax", metric=metric)
    assert out[0, 0, 0, 1].item() == pytest.approx(1.0, abs=1e-6)
    assert out[0, 0, 0, 0].item() == 0.0  # nobody lands there


def test_gradients_input_flow_metric():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(1, 2, 4, 5, generator=g, dtype=torch.float64, requires_grad=True)
    flow = (torch.rand(1, 2, 4, 5, generator=g, dtype=torch.float64) * 1.6 - 0.8).requires_grad_()
    metric = torch.randn(1, 1, 4, 5, generator=g, dtype=torch.float64, requires_grad=True)
    def fn(a, f, m):
        return softsplat(a, f, mode="softmax", metric=m)

    assert torch.autograd.gradcheck(fn, (x, flow, metric))


def test_nan_flow_is_dropped_and_shapes_checked():
    x = torch.ones(1, 1, 2, 2)
    flow = torch.zeros(1, 2, 2, 2)
    flow[0, 0, 0, 0] = float("nan")
    out = softsplat(x, flow, mode="summation")
    assert torch.isfinite(out).all() and out.sum().item() == pytest.approx(3.0)
    with pytest.raises(ValueError, match="flow"):
        softsplat(x, torch.zeros(1, 3, 2, 2), mode="summation")
    with pytest.raises(ValueError, match="metric"):
        softsplat(x, flow, mode="softmax")
    with pytest.raises(ValueError, match="mode"):
        softsplat(x, flow, mode="linear")


def test_bfloat16_input_keeps_dtype():
    x = torch.randn(1, 3, 4, 4).bfloat16()
    out = softsplat(x, torch.zeros(1, 2, 4, 4), mode="average")
    assert out.dtype == torch.bfloat16


@pytest.mark.parametrize("threads", [1, 2])
def test_splat_without_autograd_is_the_scatter_bit_for_bit(threads):
    # Inference on the CPU splats with a sparse matrix product whose rows keep the scatter's order of
    # sums; training (autograd) keeps scatter_add_. Both must agree exactly, in fp32 and under autocast.
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(0)
        flow = torch.randn(2, 2, 24, 40) * 3  # many collisions, many targets outside the image
        values = torch.randn(2, 33, 24, 40)
        targets = splat_targets(flow)
        scattered = targets.splat(values.clone().requires_grad_()).detach()
        with torch.no_grad():
            product = targets.splat(values)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                under_autocast = targets.splat(values)
            # the batch is block-diagonal: sample 1 alone gives its own rows
            alone = splat_targets(flow[1:]).splat(values[1:])
    finally:
        torch.set_num_threads(previous)
    assert not torch.equal(targets.weight, targets.weight.round())  # real bilinear weights
    assert torch.equal(product, scattered)
    assert under_autocast.dtype == torch.float32 and torch.equal(under_autocast, scattered)
    assert torch.equal(alone, scattered[1:])


def test_splat_of_a_channels_last_map_is_the_same_and_stays_channels_last():
    # bf16 inference runs the network in channels-last: the product reads and writes such maps as views.
    torch.manual_seed(1)
    flow = torch.randn(1, 2, 16, 24) * 3
    values = torch.randn(1, 8, 16, 24)
    targets = splat_targets(flow)
    with torch.no_grad():
        plain = targets.splat(values)
        last = targets.splat(values.contiguous(memory_format=torch.channels_last))
    assert plain.is_contiguous()
    assert last.is_contiguous(memory_format=torch.channels_last) and not last.is_contiguous()
    assert torch.equal(last, plain)
