"""The native CPU inference kernels (mmsf/ops/cpu_kernels.cpp) against the torch forms they replace."""

from __future__ import annotations

import logging
import os
import shutil

import pytest
import torch
import torch.nn.functional as F

from mmsf.losses import census
from mmsf.models import build_model
from mmsf.models.correlation import cost_volume
from mmsf.models.warping import warp_by_sceneflow
from mmsf.ops import cpu_kernels, splatting
from mmsf.ops.splatting import splat_targets

pytestmark = pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                                reason="no C++ compiler: the native CPU kernels cannot be built here")


@pytest.fixture(scope="module", autouse=True)
def built():
    assert cpu_kernels._load(), "the native CPU kernels did not build (see the warning above)"


def _smooth_flow(h: int, w: int, amplitude: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    coarse = torch.randn(1, 2, 3, 5, generator=g) * amplitude
    return F.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=True)


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
@pytest.mark.parametrize("channels", [1, 5, 21, 96])
def test_splat_is_bit_identical_to_the_scatter(layout, channels, monkeypatch):
    torch.manual_seed(channels)
    h, w = 13, 37
    flow = _smooth_flow(h, w, 6.0, channels) + torch.randn(1, 2, h, w)  # collisions and pixels leaving
    targets = splat_targets(flow)
    values = torch.randn(2, channels, h, w).contiguous(memory_format=layout)  # both directions, one flow
    scale = torch.rand(1, 1, h, w)
    monkeypatch.setattr(splatting, "CPU_INFERENCE_PRODUCT", False)  # the scatter
    scattered = torch.cat([targets.splat(values[:1].contiguous()), targets.splat(values[1:].contiguous())])
    got = cpu_kernels.splat(values, targets.index, targets.weight, scale)
    assert torch.equal(got, scattered * scale)
    assert got.is_contiguous(memory_format=layout)
    assert torch.equal(cpu_kernels.splat(values, targets.index, targets.weight), scattered)


def test_splat_rejects_mismatched_targets():
    targets = splat_targets(torch.zeros(2, 2, 4, 5))
    with pytest.raises(RuntimeError, match="B dividing 3"):
        cpu_kernels.splat(torch.zeros(3, 2, 4, 5), targets.index, targets.weight)
    with pytest.raises(RuntimeError, match="float32"):
        cpu_kernels.splat(torch.zeros(2, 2, 4, 5, dtype=torch.float64), targets.index, targets.weight)


@pytest.mark.parametrize("shape", [(2, 64, 9, 40), (1, 7, 5, 3), (2, 192, 4, 13), (1, 3, 1, 17)])
def test_cost_volume_matches_the_torch_form(shape):
    torch.manual_seed(sum(shape))
    a, b = torch.randn(shape), torch.randn(shape)
    reference = F.leaky_relu(cost_volume(a, b, max_displacement=4), 0.1)
    got = cpu_kernels.cost_volume_leaky(a, b, 0.1)
    assert got.shape == reference.shape and got.dtype == torch.float32
    torch.testing.assert_close(got, reference, rtol=1e-5, atol=1e-6)
    # Channels-last features (the bf16 network's layout) give the same volume, channels-last.
    cl = cpu_kernels.cost_volume_leaky(a.contiguous(memory_format=torch.channels_last),
                                       b.contiguous(memory_format=torch.channels_last), 0.1)
    assert cl.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(cl, got, rtol=0, atol=0)


def test_cost_volume_reads_bf16_as_float32():
    torch.manual_seed(3)
    a, b = torch.randn(2, 32, 8, 21).bfloat16(), torch.randn(2, 32, 8, 21).bfloat16()
    got = cpu_kernels.cost_volume_leaky(a.contiguous(memory_format=torch.channels_last), b, 0.1)
    reference = F.leaky_relu(cost_volume(a.float(), b.float(), max_displacement=4), 0.1)
    torch.testing.assert_close(got, reference, rtol=1e-5, atol=1e-6)


def test_cosine_mask_matches_the_torch_form():
    torch.manual_seed(5)
    a = torch.randn(2, 24, 11, 30)
    b = a + torch.randn(2, 24, 11, 30) * torch.rand(2, 1, 11, 30) * 3  # cosines spread over (-1, 1)
    cos = (a * b).sum(1, keepdim=True) / (a.norm(dim=1, keepdim=True) * b.norm(dim=1, keepdim=True) + 1e-8)
    reference = (cos > 0.5).float()
    assert 0.2 < reference.mean() < 0.8
    for x in (a, a.contiguous(memory_format=torch.channels_last)):
        got = cpu_kernels.cosine_above(x, b, 0.5)
        differ = got != reference  # only where the cosine is within rounding of the threshold
        assert differ.sum() == 0 or (cos[differ] - 0.5).abs().max().item() < 1e-6


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_warp_matches_grid_sample(dtype):
    torch.manual_seed(7)
    n, c, h, w = 2, 12, 14, 33
    x = torch.randn(n, c, h, w).to(dtype)
    if dtype == torch.bfloat16:
        x = x.contiguous(memory_format=torch.channels_last)
    sceneflow = torch.randn(n, 3, h, w) * 0.4  # many samples leave the image
    disparity = torch.rand(n, 1, h, w) * 0.1 + 0.01
    k = torch.tensor([[0.9 * w, 0.0, w / 2], [0.0, 2.7 * h, h / 2], [0.0, 0.0, 1.0]]).expand(n, 3, 3)
    with torch.no_grad():
        with cpu_kernels.switched(False):
            reference = warp_by_sceneflow(x, sceneflow, disparity, k, baseline=0.54)
        got = warp_by_sceneflow(x, sceneflow, disparity, k, baseline=0.54)
    assert got.dtype == dtype and got.shape == x.shape
    assert (reference == 0).float().mean() > 0.1  # the inside mask is exercised
    atol = 1e-5 if dtype == torch.float32 else 1e-2  # bf16: the torch form rounds twice
    torch.testing.assert_close(got.float(), reference.float(), rtol=0, atol=atol)


def test_network_inference_matches_the_torch_forms():
    """The bound every inference output keeps: the kernels' float32 rounding, through the network."""
    torch.manual_seed(0)
    model = build_model("mmsf").eval()
    h, w = 64, 192
    frames = torch.rand(1, 4, 3, h, w)
    k = torch.tensor([[0.9 * w, 0.0, w / 2], [0.0, 2.7 * h, h / 2], [0.0, 0.0, 1.0]])[None]
    with torch.no_grad():
        with cpu_kernels.switched(False):
            reference = model(frames, k)
        got = model(frames, k)
    for ref, out in ((reference.disparity[0], got.disparity[0]),
                     (reference.sceneflow_forward[0], got.sceneflow_forward[0])):
        rel = (out - ref).abs().mean() / ref.abs().mean()
        assert rel < 1e-4, rel


def test_kernels_stay_out_of_autograd_and_off_switch():
    x = torch.zeros(1, 2, 3, 4, requires_grad=True)
    assert not cpu_kernels.usable(x)
    with torch.no_grad():
        assert cpu_kernels.usable(x)
        with cpu_kernels.switched(False):
            assert not cpu_kernels.usable(x)
        assert not cpu_kernels.usable(x.double())


def test_a_failed_build_warns_once_and_falls_back(tmp_path, monkeypatch, caplog):
    broken = tmp_path / "cpu_kernels.cpp"
    broken.write_text("this is not C++\n")
    monkeypatch.setattr(cpu_kernels, "SOURCE", broken)
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "build"))
    cpu_kernels._load.cache_clear()
    try:
        with caplog.at_level(logging.WARNING, logger="mmsf.ops.cpu_kernels"):
            assert cpu_kernels._load() is False
            assert cpu_kernels._load() is False
        warnings = [r for r in caplog.records if "could not be built" in r.getMessage()]
        assert len(warnings) == 1 and "pure-torch" in warnings[0].getMessage()
    finally:
        cpu_kernels._load.cache_clear()
        monkeypatch.undo()
        assert cpu_kernels._load()



def test_a_build_killed_midway_does_not_block_the_next(tmp_path):
    """torch's build lock file left by a killed build is cleared under mmsf's own flock."""
    import subprocess
    import sys

    name = cpu_kernels._build_name()
    stale = tmp_path / "py-build" / name
    env = {**os.environ, "TORCH_EXTENSIONS_DIR": str(tmp_path / "py-build")}
    probe = ("from torch.utils import cpp_extension as c; import sys; "
             f"print(c._get_build_directory({name!r}, verbose=False))")
    build_dir = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True,
                               check=True).stdout.strip()
    assert build_dir == str(stale)
    (stale / "lock").write_text("")  # what a build killed mid-way leaves
    code = "from mmsf.ops import cpu_kernels; import sys; sys.exit(0 if cpu_kernels._load() else 3)"
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]


def test_bf16_network_with_the_kernels_stays_as_close_to_fp32_as_without():
    """Under bf16 the kernels (and oneDNN's fused convolutions) round differently from the torch forms;
    against the float32 network their error is of the torch forms' size. Random weights make single
    seeds chaotic (thresholded validity and inside masks: 1.3-9.0 % per seed), so the bound is over seeds:
    measured mean relative scene-flow error 3.5 % with the kernels against 4.4 % without, seeds 0-4."""
    errors = {True: [], False: []}
    for seed in range(5):
        torch.manual_seed(seed)
        model = build_model("mmsf").eval()
        h, w = 64, 96
        frames = torch.rand(1, 4, 3, h, w)
        k = torch.tensor([[0.9 * w, 0.0, w / 2], [0.0, 2.7 * h, h / 2], [0.0, 0.0, 1.0]])[None]
        for fast in (True, False):
            with torch.no_grad(), cpu_kernels.switched(fast):
                ref = model(frames, k).sceneflow_forward[0]
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    low = model(frames, k).sceneflow_forward[0].float()
            errors[fast].append(((low - ref).abs().mean() / ref.abs().mean()).item())
    mean = {fast: sum(e) / len(e) for fast, e in errors.items()}
    assert mean[True] < 0.06 and mean[True] < 2.0 * mean[False], errors


def _census_pair(b: int, h: int, w: int, seed: int, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(b, 3, h, w, generator=g, dtype=dtype)
    reconstructed = (image + 0.1 * torch.randn(b, 3, h, w, generator=g, dtype=dtype)).clamp(0, 1)
    mask = torch.rand(b, 1, h, w, generator=g) > 0.3
    return image, reconstructed, mask


def _graph_nodes(tensor: torch.Tensor) -> set[str]:
    """The type names of the autograd graph's nodes behind ``tensor``."""
    names, seen, todo = set(), set(), [tensor.grad_fn]
    while todo:
        node = todo.pop()
        if node is not None and id(node) not in seen:
            seen.add(id(node))
            names.add(type(node).__name__)
            todo.extend(next_fn for next_fn, _ in node.next_functions)
    return names


@pytest.mark.parametrize("loss_fn", [census.occlusion_aware_census_loss, census.census_loss])
@pytest.mark.parametrize(("shape", "patch", "border"),
                         [((2, 23, 41), 7, 3), ((1, 2, 3), 7, 0), ((3, 9, 5), 3, 1), ((1, 12, 30), 5, 0)])
def test_census_loss_and_its_gradients_match_the_torch_form_in_float64(loss_fn, shape, patch, border):
    """The kernel's float32 loss and gradients (both images) against the torch form computed in float64,
    no further off than the float32 torch form is: the backward's formulas, the replicate padding's
    folding at the borders, the visibility weights."""
    image, reconstructed, mask = _census_pair(*shape, seed=sum(shape) + patch)
    results = {}
    for name, dtype, kernel in (("kernel", torch.float32, True), ("torch", torch.float32, False),
                                ("reference", torch.float64, False)):
        a = image.to(dtype, copy=True).requires_grad_()
        b = reconstructed.to(dtype, copy=True).requires_grad_()
        with cpu_kernels.switched(kernel):
            loss = loss_fn(image=a, reconstructed=b, mask=mask, patch_size=patch, border=border)
        loss.backward()
        results[name] = [loss.detach().double(), a.grad.double(), b.grad.double()]
    reference = results["reference"]
    assert float(reference[0]) > 0.05 and all(float(g.abs().max()) > 0 for g in reference[1:])
    for got, want, torch_form in zip(results["kernel"], reference, results["torch"]):
        scale = float(want.abs().max())
        error, torch_error = (float((x - want).abs().max()) / scale for x in (got, torch_form))
        # Both float32 forms are ~1e-5 off float64 (the robust power), 5e-4 on a 2x3 image, where the
        # padding replicates every pixel many times; a wrong formula is off by 1e-1 and more.
        assert error <= 3 * torch_error + 1e-5, (error, torch_error)


def test_census_kernel_is_used_and_matches_the_float32_torch_form():
    image, reconstructed, mask = _census_pair(2, 40, 64, seed=3)
    out = {}
    for enabled in (True, False):
        b = reconstructed.clone().requires_grad_()
        with cpu_kernels.switched(enabled):
            loss = census.occlusion_aware_census_loss(image=image, reconstructed=b, mask=mask)
        assert ("_CensusMeanBackward" in _graph_nodes(loss)) == enabled
        loss.backward()
        out[enabled] = (loss.detach(), b.grad)
    torch.testing.assert_close(out[True][0], out[False][0], rtol=1e-6, atol=0)
    scale = float(out[False][1].abs().max())
    torch.testing.assert_close(out[True][1], out[False][1], rtol=0, atol=1e-6 * scale)


def test_census_kernel_gradient_is_bit_identical_with_1_and_2_threads():
    image, reconstructed, mask = _census_pair(2, 31, 57, seed=4)
    before = torch.get_num_threads()
    grads = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            b = reconstructed.clone().requires_grad_()
            census.occlusion_aware_census_loss(image=image, reconstructed=b, mask=mask).backward()
            grads.append(b.grad)
    finally:
        torch.set_num_threads(before)
    assert torch.equal(grads[0], grads[1])


def test_census_kernel_rejects_bad_inputs():
    gray = torch.rand(1, 1, 6, 7)
    with pytest.raises(RuntimeError, match="patch size must be odd"):
        torch.ops.mmsf_cpu.census_mean(gray, gray, None, 4)
    with pytest.raises(RuntimeError, match=r"two equal float32 CPU images \(B, 1, H, W\)"):
        torch.ops.mmsf_cpu.census_mean(gray, torch.rand(1, 1, 6, 8), None, 7)
    with pytest.raises(RuntimeError, match="visibility must be float32"):
        torch.ops.mmsf_cpu.census_mean(gray, gray, torch.ones(1, 1, 6, 7, dtype=torch.bool), 7)
    with pytest.raises(ValueError, match="must not require a gradient"):
        cpu_kernels.census_mean(gray, gray, torch.ones(1, 1, 6, 7, requires_grad=True), 7)


@pytest.mark.parametrize("channels", [1, 7, 96])
def test_trainable_splat_forward_is_the_scatter_and_its_gradients_match(channels):
    torch.manual_seed(channels)
    h, w = 11, 29
    flow = (_smooth_flow(h, w, 5.0, channels) + torch.randn(1, 2, h, w)).repeat(2, 1, 1, 1)
    flow[1] = flow[1].flip(-1)
    metric = torch.randn(2, 1, h, w)
    results = {}
    for enabled in (True, False):
        values = torch.randn(2, channels, h, w, generator=torch.Generator().manual_seed(1))
        values.requires_grad_()
        m = metric.clone().requires_grad_()
        with cpu_kernels.switched(enabled):
            weighted, _ = splatting.softmax_weights(splat_targets(flow), m)
            out = weighted.splat(values)
        assert ("_SplatBackward" in _graph_nodes(out)) == enabled
        (out * torch.linspace(-1, 2, out.numel()).reshape(out.shape)).sum().backward()
        results[enabled] = (out.detach(), values.grad, m.grad)
    (out_k, dv_k, dm_k), (out_t, dv_t, dm_t) = results[True], results[False]
    assert torch.equal(out_k, out_t)  # the scatter's sums, bit for bit
    torch.testing.assert_close(dv_k, dv_t, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(dm_k, dm_t, rtol=1e-5, atol=1e-5 * float(dm_t.abs().max()))
    assert float(dm_t.abs().max()) > 0 and float(dv_t.abs().max()) > 0


def test_trainable_splat_backward_rejects_bad_inputs():
    targets = splat_targets(torch.zeros(1, 2, 4, 5))
    with pytest.raises(RuntimeError, match="one shape"):
        torch.ops.mmsf_cpu.splat_backward(torch.zeros(1, 2, 4, 5), torch.zeros(1, 3, 4, 5), targets.index,
                                          targets.weight, True, True)
    with pytest.raises(RuntimeError, match=r"\(B, 4 H W\)"):
        torch.ops.mmsf_cpu.splat_backward(torch.zeros(1, 2, 4, 6), torch.zeros(1, 2, 4, 6), targets.index,
                                          targets.weight, True, True)


def test_trainable_splat_gradients_are_bit_identical_with_1_and_2_threads():
    h, w = 17, 45
    flow = _smooth_flow(h, w, 6.0, 9).repeat(2, 1, 1, 1) + torch.randn(2, 2, h, w)
    before = torch.get_num_threads()
    grads = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            values = torch.randn(2, 40, h, w, generator=torch.Generator().manual_seed(2), requires_grad=True)
            metric = torch.zeros(2, 1, h, w, requires_grad=True)
            weighted, _ = splatting.softmax_weights(splat_targets(flow), metric)
            (weighted.splat(values) ** 2).sum().backward()
            grads.append((values.grad, metric.grad))
    finally:
        torch.set_num_threads(before)
    assert torch.equal(grads[0][0], grads[1][0]) and torch.equal(grads[0][1], grads[1][1])
