"""Training in the wild: the wild preset, its up-to-scale flag, the stereo pseudo disparity and the loss
switch (mmsf.wild, mmsf.losses.selfsup disparity_fit)."""

import dataclasses

import pytest
import torch

from mmsf.losses import SelfSupLossConfig, selfsup_loss
from mmsf.models import build_model
from mmsf.models.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from mmsf.wild.camera import (
    convention_focal_per_width,
    convention_intrinsics,
    inference_camera,
    is_up_to_scale,
    with_convention_camera,
)
from mmsf.wild.logit_calibration import logit_statistics, set_normalization
from mmsf.wild.pseudo_disparity import fit_batch_scale, sgbm_pseudo_disparity, stereo_pseudo_disparity

H, W = 32, 64


def _k(b):
    k = torch.as_tensor(convention_intrinsics(height=H, width=W), dtype=torch.float32)
    return k.expand(b, 3, 3).clone()


def test_wild_preset_normalises_the_disparity_logit_per_image():
    torch.manual_seed(0)
    plain, wild = build_model("mmsf"), build_model("wild")
    wild.load_state_dict(plain.state_dict())  # same weights: --init from a self-supervised model works
    spread, centre = torch.tensor([5.0, 0.2]).view(2, 1, 1, 1), torch.tensor([3.0, -1.0]).view(2, 1, 1, 1)
    logit = torch.randn(2, 1, 8, 12) * spread + centre
    norm = torch.logit(wild._disparity(logit, 0) / 0.3, eps=0).double()
    assert torch.allclose(norm.mean(dim=(1, 2, 3)), torch.zeros(2, dtype=torch.float64), atol=1e-4)
    std = norm.std(dim=(1, 2, 3), unbiased=False)
    assert torch.allclose(std, torch.ones(2, dtype=torch.float64), atol=1e-3)
    assert torch.equal(norm.flatten(1).argsort(dim=1), logit.flatten(1).argsort(dim=1))  # order kept
    assert torch.allclose(plain._disparity(logit, 0), torch.sigmoid(logit) * 0.3)
    frames = torch.rand(1, 3, 3, H, W)
    with torch.no_grad():
        assert not torch.allclose(wild(frames, _k(1)).disparity[0], plain(frames, _k(1)).disparity[0])


def test_mean_mode_replaces_only_the_per_image_mean_of_the_logit():
    wild = build_model("wild", disparity_normalization_mode="mean")
    wild.disparity_logit_affine[0] = torch.tensor([0.7, -2.0])  # the std entry is not used in this mode
    spread, centre = torch.tensor([5.0, 0.2]).view(2, 1, 1, 1), torch.tensor([3.0, -1.0]).view(2, 1, 1, 1)
    logit = torch.randn(2, 1, 8, 12, generator=torch.Generator().manual_seed(1)) * spread + centre
    out = torch.logit(wild._disparity(logit, 0) / 0.3, eps=0).double()
    assert torch.allclose(out.mean(dim=(1, 2, 3)), torch.full((2,), -2.0, dtype=torch.float64), atol=1e-3)
    # the spread (the scene's log-disparity contrast) is kept: out = logit - its mean - 2
    expected = logit.double() - logit.double().mean(dim=(1, 2, 3), keepdim=True) - 2.0
    assert torch.allclose(out, expected, atol=1e-3)
    assert is_up_to_scale(wild) and wild.spec["overrides"] == {"disparity_normalization_mode": "mean"}
    with pytest.raises(ValueError, match=r"disparity_normalization_mode must be one of \['layer', 'mean'\]"):
        build_model("wild", disparity_normalization_mode="median")


def test_sgbm_pseudo_disparity_measures_a_known_shift():
    # a textured left image and its right view shifted by 3 px (a point at x in the left is at x - 3 in
    # the right): block matching finds 3 px on most of the image, as a fraction of the width
    g = torch.Generator().manual_seed(0)
    noise = torch.rand(2, 3, 16, 40, generator=g)
    base = torch.nn.functional.interpolate(noise, size=(64, 100), mode="bicubic", align_corners=False)
    base = base.clamp(0, 1)
    left, right = base[..., :96], base[..., 3:99]
    pseudo, valid = sgbm_pseudo_disparity(left, right)
    assert pseudo.shape == valid.shape == (2, 1, 64, 96) and valid.dtype == torch.bool
    assert valid.float().mean() > 0.5
    px = pseudo[valid] * 96
    assert abs(float(px.median()) - 3.0) < 0.1 and float((px - 3.0).abs().lt(0.5).float().mean()) > 0.9
    with pytest.raises(ValueError, match=r"\(N, 3, H, W\)"):
        sgbm_pseudo_disparity(left, right[..., :90])


def test_the_fit_options_are_checked():
    with pytest.raises(ValueError, match="loss.pseudo_disparity must be 'network' or 'sgbm'"):
        SelfSupLossConfig(disparity_fit=True, pseudo_disparity="flow")
    with pytest.raises(ValueError, match="loss.disparity_fit_mode must be 'affine', 'ratio' or 'search'"):
        SelfSupLossConfig(disparity_fit=True, disparity_fit_mode="median")
    pair = dict(left=torch.rand(1, 3, H, W), right=torch.rand(1, 3, H, W), k=_k(1),
                disparity=torch.rand(1, 1, H, W))
    with pytest.raises(ValueError, match="mode must be 'affine' or 'ratio'"):
        fit_batch_scale(build_model("wild"), **pair, mode="median")
    with pytest.raises(ValueError, match="pseudo_disparity must be 'network' or 'sgbm'"):
        fit_batch_scale(build_model("wild"), **pair, pseudo_disparity="flow")


def test_calibration_starts_the_wild_model_from_its_initialising_model(tmp_path):
    torch.manual_seed(0)
    plain, wild = build_model("mmsf"), build_model("wild")
    wild.load_state_dict(plain.state_dict())  # no affine in the plain weights: the released (1, 0)
    assert torch.equal(wild.disparity_logit_affine, torch.tensor([[1.0, 0.0]]).repeat(len(wild.decoders), 1))
    frames, k = torch.rand(2, 5, 3, H, W), _k(2)
    sums = logit_statistics(wild, frames, k)
    assert wild.disparity_normalization  # switched back on after the probe
    assert {n for n in sums} == {f"{s}/{lvl}" for s in ("std", "mean") for lvl in range(len(wild.decoders))}
    assert all(count == 2 * 3 for _, count in sums.values())  # 2 clips x 3 triplets per level

    def log_error(model):
        with torch.no_grad():
            ref, out = plain(frames, k).disparity, model(frames, k).disparity
        return [float((torch.log(o) - torch.log(r)).abs().mean()) for o, r in zip(out, ref)]

    before = log_error(wild)
    affine = set_normalization(wild, {n: total / count for n, (total, count) in sums.items()})
    after = log_error(wild)
    assert (affine[:, 0] > 0).all() and not torch.equal(affine, torch.tensor([[1.0, 0.0]]).repeat(4, 1))
    assert all(a < 0.35 * b for a, b in zip(after, before)), (before, after)  # finest 0.29 -> 0.08
    save_checkpoint(path=tmp_path / "w.ckpt", model=wild)  # the affine is part of the weights
    again = build_model("wild")
    again.load_state_dict(read_checkpoint(tmp_path / "w.ckpt")["state_dict"])
    assert torch.equal(again.disparity_logit_affine, affine)
    bad = {n: (total / count) * (-1 if n.startswith("std") else 1) for n, (total, count) in sums.items()}
    with pytest.raises(ValueError, match="not usable"):
        set_normalization(wild, bad)
    with pytest.raises(ValueError, match="no disparity normalisation"):
        logit_statistics(plain, frames, k)


def test_is_up_to_scale_for_models_specs_and_checkpoints(tmp_path):
    assert is_up_to_scale(build_model("wild")) and not is_up_to_scale(build_model("mmsf"))
    assert is_up_to_scale(build_model("mmsf", disparity_normalization=True))
    assert is_up_to_scale({"preset": "wild", "overrides": {}})
    assert not is_up_to_scale({"preset": "wild", "overrides": {"disparity_normalization": False}})
    save_checkpoint(path=tmp_path / "w.ckpt", model=build_model("wild"))
    save_checkpoint(path=tmp_path / "m.ckpt", model=build_model("official"))
    assert is_up_to_scale(tmp_path / "w.ckpt") and not is_up_to_scale(str(tmp_path / "m.ckpt"))
    with pytest.raises(TypeError, match="spec dict"):
        is_up_to_scale(3)
    k = inference_camera(build_model("wild"), image_hw=(360, 640))
    assert k.tolist() == [[700.0, 0.0, 320.0], [0.0, 700.0, 180.0], [0.0, 0.0, 1.0]]
    assert inference_camera(build_model("mmsf"), image_hw=(360, 640)) is None


def test_convention_focal_is_a_model_option_that_inference_and_checkpoints_keep(tmp_path):
    model = build_model("wild", convention_focal_per_width=0.58)
    assert convention_focal_per_width(model) == 0.58 and convention_focal_per_width(model.spec) == 0.58
    save_checkpoint(path=tmp_path / "c.ckpt", model=model)
    assert convention_focal_per_width(tmp_path / "c.ckpt") == 0.58
    assert convention_focal_per_width(load_checkpoint(tmp_path / "c.ckpt")) == 0.58  # rebuilt from its spec
    assert convention_focal_per_width(build_model("wild")) is None  # the data's camera (700 px shards)
    assert convention_focal_per_width(build_model("mmsf")) is None
    # f = 0.58 W at any resolution, principal point at the centre
    assert inference_camera(model, image_hw=(360, 640)).tolist() == [
        [0.58 * 640, 0.0, 320.0], [0.0, 0.58 * 640, 180.0], [0.0, 0.0, 1.0]]
    assert convention_intrinsics(height=64, width=96, focal_per_width=0.5)[0, 0] == 48.0
    for bad in (0, -0.5, "0.58", True):
        with pytest.raises(ValueError, match="convention_focal_per_width must be None or > 0"):
            build_model("wild", convention_focal_per_width=bad)
    with pytest.raises(ValueError, match="only with disparity_normalization"):
        build_model("mmsf", convention_focal_per_width=0.58)  # a metric model uses the real camera


def test_a_convention_model_trains_with_its_camera_whatever_the_shards_assume():
    from mmsf.data.loading.batch import ClipBatch
    from mmsf.training.self_supervised import SelfSupStep

    b, t = 1, 4
    left = torch.rand(b, t, 3, H, W, generator=torch.Generator().manual_seed(5))

    def batch(k):
        k = k.expand(b, 3, 3).clone()
        k[:, 0, 2], k[:, 1, 2] = 30.5, 15.0  # a crop moved the principal point: kept
        return ClipBatch(left=left, right=torch.roll(left, -2, dims=-1), k_left=k, k_right=k.clone(),
                         baseline=torch.full((b,), 0.54), keys=["clip"])

    shards, other = batch(_k(1)), batch(_k(1) * torch.tensor([[3.0], [3.0], [1.0]]))  # f 700 / 2100 px
    converted = with_convention_camera(build_model("wild", convention_focal_per_width=0.5), shards)
    assert converted.k_left[0].tolist() == [[32.0, 0.0, 30.5], [0.0, 32.0, 15.0], [0.0, 0.0, 1.0]]
    assert torch.equal(converted.k_right, converted.k_left) and shards.k_left[0, 0, 0] == 700.0
    again = with_convention_camera(build_model("wild", convention_focal_per_width=0.5), converted)
    assert torch.equal(again.k_left, converted.k_left)  # idempotent
    assert with_convention_camera(build_model("wild"), shards) is shards
    cfg = SelfSupLossConfig(disparity_fit=True, disparity_fit_mode="search")
    totals = {}
    for name, focal in (("convention", 0.5), ("data", None)):
        torch.manual_seed(2)
        step = SelfSupStep(build_model("wild", convention_focal_per_width=focal), loss_config=cfg, amp=False)
        with torch.no_grad():
            totals[name] = [float(step(x)[0]) for x in (shards, other)]
    assert totals["convention"][0] == totals["convention"][1]  # the shards' camera no longer matters
    assert totals["data"][0] != totals["data"][1]


@pytest.mark.parametrize("preset", ["wild", "baseline_2frame"])
def test_stereo_pseudo_disparity_shapes_and_validity(preset):
    torch.manual_seed(1)
    model = build_model(preset)
    left = torch.rand(3, 3, H, W)
    right = torch.roll(left, shifts=-2, dims=-1)
    pseudo, valid = stereo_pseudo_disparity(model, left, right, _k(3))
    assert pseudo.shape == (3, 1, H, W) and valid.shape == (3, 1, H, W) and valid.dtype == torch.bool
    assert (pseudo[valid] > 0).all() and torch.isfinite(pseudo).all()


def _fake_output(b, s, scales=((H, W), (H // 2, W // 2))):
    from mmsf.models.outputs import SceneFlowOutput

    g = torch.Generator().manual_seed(3)
    disp = [0.02 + 0.05 * torch.rand(b, s, 1, h, w, generator=g) for h, w in scales]
    sf_f = [0.05 * torch.randn(b, s, 3, h, w, generator=g) for h, w in scales]
    sf_b = [0.05 * torch.randn(b, s, 3, h, w, generator=g) for h, w in scales]
    return SceneFlowOutput(disparity=disp, sceneflow_forward=sf_f, sceneflow_backward=sf_b)


def test_disparity_fit_scales_only_the_disparity_term():
    b, t = 2, 5
    g = torch.Generator().manual_seed(4)
    left, right = torch.rand(b, t, 3, H, W, generator=g), torch.rand(b, t, 3, H, W, generator=g)
    out = _fake_output(b, t - 2)
    right_disp = [d * 0.9 for d in out.disparity]
    base = SelfSupLossConfig(scale_weights=(4.0, 2.0))
    fit_cfg = dataclasses.replace(base, disparity_fit=True)
    kw = dict(left=left, right=right, k_left=_k(b), disparity_right=right_disp,
              baseline=torch.full((b,), 0.54), detach_disparity=False)
    _, plain = selfsup_loss(output=out, config=base, **kw)
    ones, zeros = torch.ones(b * 3), torch.zeros(b * 3)
    _, identity = selfsup_loss(output=out, config=fit_cfg, disparity_scale=(ones, zeros), **kw)
    for key in ("dp", "sf", "dp_photo", "dp_smooth"):
        assert torch.allclose(plain[key], identity[key])
    a, off = torch.full((b * 3,), 1.7), torch.full((b * 3,), 0.004)
    _, scaled = selfsup_loss(output=out, config=fit_cfg, disparity_scale=(a, off), **kw)
    scaled_out = out.map(lambda d: 1.7 * d + 0.004, lambda f: f)
    _, direct = selfsup_loss(output=scaled_out, config=base, **{**kw, "disparity_right": [
        1.7 * d + 0.004 for d in right_disp]})
    assert torch.allclose(scaled["dp_photo"], direct["dp_photo"])  # the warp and mask see a d + b
    assert torch.allclose(scaled["dp_smooth"], plain["dp_smooth"])  # smoothness keeps d (released)
    # the scene-flow terms keep the normalised d (only their stereo mask comes from a d_R + b, as released)
    assert not torch.allclose(scaled["sf"], direct["sf"])
    assert not torch.allclose(scaled["dp_photo"], plain["dp_photo"])
    assert scaled["fit_a"] == pytest.approx(1.7)
    with pytest.raises(ValueError, match="disparity_fit is on"):
        selfsup_loss(output=out, config=fit_cfg, **kw)
    with pytest.raises(ValueError, match="disparity_fit is off"):
        selfsup_loss(output=out, config=base, disparity_scale=(ones, zeros), **kw)
    with pytest.raises(ValueError, match="one \\(a, b\\) per stereo pair"):
        selfsup_loss(output=out, config=fit_cfg, disparity_scale=(ones[:2], zeros[:2]), **kw)


@pytest.mark.parametrize(("mode", "pseudo", "fit"),
                         [("layer", "network", "affine"), ("mean", "sgbm", "ratio"),
                          ("mean", "network", "search")])
def test_training_step_fits_and_backpropagates(mode, pseudo, fit):
    from mmsf.data.loading.batch import ClipBatch
    from mmsf.training.self_supervised import SelfSupStep

    torch.manual_seed(2)
    model = build_model("wild", disparity_normalization_mode=mode)
    cfg = SelfSupLossConfig(disparity_fit=True, fit_min_pixels=16, pseudo_disparity=pseudo,
                            disparity_fit_mode=fit)
    step = SelfSupStep(model, loss_config=cfg, amp=False)
    b, t = 1, 4
    left = torch.rand(b, t, 3, H, W)
    batch = ClipBatch(left=left, right=torch.roll(left, -2, dims=-1), k_left=_k(b), k_right=_k(b),
                      baseline=torch.full((b,), 0.54), keys=["clip"])
    total, parts, _ = step(batch)
    total.backward()
    assert torch.isfinite(total) and "fit_a" in parts and float(parts["fit_a"]) > 0
    assert 0.0 <= float(parts["fit_fallback"]) <= 1.0
    if pseudo == "sgbm":  # the 2 px shift of the random texture is matched in every pair: no fallback
        assert float(parts["fit_fallback"]) == 0.0 and float(parts["fit_b"]) == 0.0
    if fit == "search":
        assert float(parts["fit_b"]) == 0.0
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_scale_search_recovers_the_scale_of_a_known_shift():
    # the right view is the left shifted by 3 px; the "network" says a constant disparity of 3 / (k W)
    # with a different k per stereo pair: the disparity term is lowest at a = k, and the search finds it
    from mmsf.losses.selfsup import disparity_scale_search
    from mmsf.models.outputs import SceneFlowOutput

    g = torch.Generator().manual_seed(0)
    frames = []
    for _ in range(4):
        noise = torch.rand(1, 3, 16, 40, generator=g)
        frames.append(torch.nn.functional.interpolate(noise, size=(64, 100), mode="bicubic").clamp(0, 1))
    base = torch.stack(frames, dim=1)  # (1, 4, 3, 64, 100)
    left, right = base[..., :96], base[..., 3:99]
    k = torch.tensor([0.5, 2.2])  # one per stereo pair (frames 1 and 2 of the 4-frame clip)
    disp = (3.0 / 96 / k).view(1, 2, 1, 1, 1).expand(1, 2, 1, 64, 96).contiguous()
    sf = torch.zeros(1, 2, 3, 64, 96)
    out = SceneFlowOutput(disparity=[disp], sceneflow_forward=[sf], sceneflow_backward=[sf])
    fit = disparity_scale_search(left=left, right=right, output=out, disparity_right=[disp],
                                 config=SelfSupLossConfig(disparity_fit=True, disparity_fit_mode="search"))
    assert fit.a.shape == (2,) and not fit.fallback.any() and torch.equal(fit.b, torch.zeros(2))
    assert torch.allclose(fit.a, k, rtol=0.05), fit.a


def test_scale_search_edges_and_bad_losses_fall_back():
    from mmsf.wild.scale_fit import search_disparity_scale

    target = torch.tensor([0.3, 1.0, 2.7, 20.0, 1.0])

    def loss_at(a):
        loss = (torch.log(a) - torch.log(target)) ** 2
        loss[4] = float("nan")  # a pair whose loss is never finite
        return loss

    fit = search_disparity_scale(loss_at, 5)
    assert torch.allclose(fit.a[:3], target[:3], rtol=1e-4)  # a parabola in log a is found exactly
    assert fit.a[3] == pytest.approx(8.0) and fit.a[4] == 1.0  # the grid's end; no finite loss: 1
    assert fit.fallback.tolist() == [False, False, False, True, True]
    with pytest.raises(ValueError, match=r"loss_at must return \(5,\)"):
        search_disparity_scale(lambda a: a[:2], 5)
    with pytest.raises(ValueError, match="steps >= 3"):
        search_disparity_scale(loss_at, 5, steps=2)
