"""Self-supervised loss on an exact synthetic world: a textured fronto-parallel plane seen by a stereo
rig that translates sideways, so the true disparity and scene flow are known constants."""

import math

import pytest
import torch

import mmsf.losses.selfsup as selfsup_module
from mmsf.losses.selfsup import SelfSupLossConfig, max_balance, selfsup_loss
from mmsf.models.outputs import SceneFlowOutput

H, W, B = 32, 96, 2
FX, BASELINE = 100.0, 0.54
DISP_PX, FLOW_PX = 4.0, 3.0  # true disparity and optical flow at full resolution
SCALES = [(32, 96), (16, 48), (8, 24), (4, 12)]
DEPTH = FX * BASELINE / (DISP_PX + 1e-4)  # the loss's disparity->depth rule
TX = FLOW_PX * DEPTH / FX  # lateral scene flow giving FLOW_PX at that depth


def _texture(shift: float) -> torch.Tensor:
    """(3, H, W) smooth texture evaluated at column u + shift (exact sub-pixel shifts)."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                          indexing="ij")
    u = u + shift
    chans = [0.5 + 0.18 * torch.sin(2 * math.pi * u / (9 + 2 * c) + c) + 0.12 * torch.sin(2 * math.pi * v / 7
             + 2 * c) + 0.1 * torch.sin(2 * math.pi * (u + 1.3 * v) / 13 + c) for c in range(3)]
    return torch.stack(chans).float()


def _clip(num_frames: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Left frame k = texture(u - k*flow); right frame k sees left pixel u + d."""
    left = torch.stack([_texture(-k * FLOW_PX) for k in range(num_frames)])
    right = torch.stack([_texture(DISP_PX - k * FLOW_PX) for k in range(num_frames)])
    return left.expand(B, -1, -1, -1, -1).contiguous(), right.expand(B, -1, -1, -1, -1).contiguous()


def _k() -> torch.Tensor:
    k = torch.tensor([[FX, 0.0, (W - 1) / 2], [0.0, FX, (H - 1) / 2], [0.0, 0.0, 1.0]])
    return k.expand(B, 3, 3).clone()


def _const(steps: int, channels: list[float], hw) -> torch.Tensor:
    return torch.tensor(channels).reshape(1, 1, -1, 1, 1).expand(B, steps, -1, *hw).clone()


def _output(steps: int, *, disp_px=DISP_PX, tx=TX, tz=0.0, two_frame=False, grad=False):
    disp = [_const(steps, [disp_px / W], hw).requires_grad_(grad) for hw in SCALES]
    out = SceneFlowOutput(
        disparity=disp,
        sceneflow_forward=[_const(steps, [tx, 0.0, tz], hw).requires_grad_(grad) for hw in SCALES],
        sceneflow_backward=[_const(steps, [-tx, 0.0, -tz], hw).requires_grad_(grad) for hw in SCALES],
        disparity_next=[_const(steps, [disp_px / W], hw) for hw in SCALES] if two_frame else None,
    )
    right = [_const(steps, [DISP_PX / W], hw) for hw in SCALES]
    return out, right


DEFAULT = SelfSupLossConfig()


def _loss(num_frames=4, config=DEFAULT, detach=False, two_frame=False, **kwargs):
    left, right = _clip(num_frames)
    steps = num_frames - 1 if two_frame else num_frames - 2
    out, disp_r = _output(steps, two_frame=two_frame, **kwargs)
    extra = {"disparity_right_next": disp_r} if two_frame else {}
    total, parts = selfsup_loss(left=left, right=right, k_left=_k(), output=out, disparity_right=disp_r,
                                baseline=torch.full((B,), BASELINE), detach_disparity=detach, config=config,
                                **extra)
    return total, parts, out


def test_true_disparity_and_sceneflow_beat_wrong_ones():
    total, parts, _ = _loss()
    total_wd, parts_wd, _ = _loss(disp_px=DISP_PX * 1.6)
    total_ws, parts_ws, _ = _loss(tx=-TX)
    assert parts["dp"] < parts_wd["dp"] and total < total_wd
    assert parts["sf"] < parts_ws["sf"] and total < total_ws
    assert parts["sf_photo"] < parts_ws["sf_photo"]
    # on a fronto-parallel plane any lateral motion keeps 3D points on the plane; a wrong depth motion
    # moves them off it, which only the 3D point term sees directly
    _, parts_wz, _ = _loss(tz=0.5)
    assert parts["sf_point"] < parts_wz["sf_point"] - 0.1


@pytest.mark.parametrize("photometric", ["occ_census", "census", "brightness_ssim"])
@pytest.mark.parametrize("occlusion", ["disocclusion", "fb_check"])
def test_every_variant_prefers_the_truth(photometric, occlusion):
    config = SelfSupLossConfig(photometric=photometric, occlusion=occlusion)
    _, parts, _ = _loss(config=config)
    _, parts_ws, _ = _loss(config=config, tx=-TX)
    _, parts_wd, _ = _loss(config=config, disp_px=DISP_PX * 1.6)
    assert all(torch.isfinite(v) for v in parts.values())
    assert parts["sf"] < parts_ws["sf"] and parts["dp"] < parts_wd["dp"]


def test_parts_add_up_and_balancing():
    config = SelfSupLossConfig()
    total, parts, _ = _loss(config=config, tx=TX * 1.3)
    dp = parts["dp_photo"] + config.disp_smooth_weight * parts["dp_smooth"]
    sf = (parts["sf_photo"] + config.point_weight * parts["sf_point"]
          + config.sf_smooth_weight * parts["sf_smooth"])
    assert torch.allclose(parts["dp"], dp, rtol=1e-5) and torch.allclose(parts["sf"], sf, rtol=1e-5)
    assert torch.allclose(total, 2 * torch.maximum(parts["dp"], parts["sf"]), rtol=1e-6)
    assert set(parts) == {"dp", "sf", "sf_photo", "sf_point", "sf_smooth", "dp_photo", "dp_smooth", "total"}


def test_max_balance_arithmetic():
    a = torch.tensor(2.0, requires_grad=True)
    b = torch.tensor(8.0, requires_grad=True)
    total = max_balance([a, b])
    assert total.item() == 16.0
    total.backward()
    assert a.grad.item() == 4.0 and b.grad.item() == 1.0  # factors m / t are constants
    z = torch.tensor(0.0, requires_grad=True)
    assert max_balance([z, b]).item() == 8.0  # a zero term keeps factor 1 instead of 0/0


def test_gradients_are_finite_for_the_exact_solution():
    total, _, out = _loss(grad=True)
    leaves = out.disparity + out.sceneflow_forward + out.sceneflow_backward
    grads = torch.autograd.grad(total, leaves)
    assert all(torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def test_detach_switch_cuts_the_sceneflow_gradient_into_disparity(monkeypatch):
    def constant_disparity_terms(*, left, disparity, **_):
        one = left.new_ones(())
        return one, one, torch.ones_like(disparity, dtype=torch.bool)

    # with the disparity loss replaced by a constant, disparity gets gradient only via the sf loss
    monkeypatch.setattr(selfsup_module, "disparity_terms", constant_disparity_terms)
    for detach, expect_grad in ((True, False), (False, True)):
        total, _, out = _loss(grad=True, detach=detach, tx=TX * 1.3)
        grads = torch.autograd.grad(total, out.disparity + out.sceneflow_forward, allow_unused=True)
        disp_grads, sf_grads = grads[:4], grads[4:]
        has_disp_grad = any(g is not None and g.abs().sum() > 0 for g in disp_grads)
        assert has_disp_grad == expect_grad
        assert all(g is not None and g.abs().sum() > 0 for g in sf_grads[:1])


def test_two_frame_layout():
    total, parts, _ = _loss(num_frames=2, two_frame=True)
    _, parts_ws, _ = _loss(num_frames=2, two_frame=True, tx=-TX)
    _, parts_wd, _ = _loss(num_frames=2, two_frame=True, disp_px=DISP_PX * 1.6)
    assert torch.isfinite(total)
    assert parts["sf"] < parts_ws["sf"] and parts["dp"] < parts_wd["dp"]
    # the same pair seen as a multi-frame clip of 4 frames gives the same per-pair terms
    _, parts4, _ = _loss(num_frames=4)
    assert torch.allclose(parts["sf_point"], parts4["sf_point"], rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("photometric", ["occ_census", "census"])
def test_official_border_propagation(photometric):
    ours = _loss(tx=TX * 1.5, config=SelfSupLossConfig(photometric=photometric))[1]
    official = _loss(tx=TX * 1.5, config=SelfSupLossConfig(photometric=photometric,
                                                           official_border_propagation=True))[1]
    for key in ("dp", "dp_photo", "dp_smooth", "sf_smooth"):
        assert torch.allclose(ours[key], official[key]), key
    assert not torch.allclose(ours["sf_point"], official["sf_point"])
    # the leaked border zeros act as occluded neighbours only in the occlusion-aware census
    assert torch.allclose(ours["sf_photo"], official["sf_photo"]) == (photometric == "census")


def test_bad_layouts_raise():
    left, right = _clip(3)
    out, disp_r = _output(1)
    with pytest.raises(ValueError, match="cannot pair"):
        selfsup_loss(left=left, right=right, k_left=_k(), output=out, disparity_right=disp_r,
                     baseline=torch.full((B,), BASELINE), detach_disparity=False, config=SelfSupLossConfig())
    left, right = _clip(2)
    out, disp_r = _output(1, two_frame=True)
    with pytest.raises(ValueError, match="disparity_right_next"):
        selfsup_loss(left=left, right=right, k_left=_k(), output=out, disparity_right=disp_r,
                     baseline=torch.full((B,), BASELINE), detach_disparity=False, config=SelfSupLossConfig())
    with pytest.raises(ValueError, match="scale_weights"):
        _loss(config=SelfSupLossConfig(scale_weights=(1.0, 1.0)))
