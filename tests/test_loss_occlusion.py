"""Occlusion masks: disocclusion by splatting, stereo mask, forward-backward check."""

import torch

from mmsf.losses.occlusion import (
    OCCLUSION_MASKS,
    disocclusion_mask,
    fb_consistency_mask,
    stereo_disocclusion_mask,
)


def _flow(u: float, v: float = 0.0, h: int = 8, w: int = 16, b: int = 2) -> torch.Tensor:
    flow = torch.zeros(b, 2, h, w)
    flow[:, 0], flow[:, 1] = u, v
    return flow


def test_zero_flow_gives_all_visible():
    mask = disocclusion_mask(flow=_flow(0.0))
    assert mask.dtype == torch.bool and mask.shape == (2, 1, 8, 16) and mask.all()


def test_flow_pushing_right_marks_left_strip_occluded():
    mask = disocclusion_mask(flow=_flow(3.0))
    assert not mask[..., :3].any() and mask[..., 3:].all()
    # half-pixel shift: every pixel still gets >= 0.5 > 0.499
    assert disocclusion_mask(flow=_flow(0.5)).all()


def test_less_than_half_visible_gives_all_ones():
    assert disocclusion_mask(flow=_flow(10.0)).all()  # only 6 of 16 columns receive mass


def test_stereo_mask_from_right_disparity():
    disp_r = torch.full((1, 1, 8, 16), 2.0 / 16)  # 2 px
    mask = stereo_disocclusion_mask(disparity_right=disp_r)
    assert not mask[..., :2].any() and mask[..., 2:].all()


def test_mask_is_detached():
    flow = _flow(1.0).requires_grad_(True)
    assert not disocclusion_mask(flow=flow).requires_grad


def test_fb_check():
    assert fb_consistency_mask(flow_ab=_flow(0.0), flow_ba=_flow(0.0)).all()
    consistent = fb_consistency_mask(flow_ab=_flow(3.0), flow_ba=_flow(-3.0))
    assert consistent[..., :13].all() and not consistent[..., 13:].any()  # x + 3 leaves the image
    assert not fb_consistency_mask(flow_ab=_flow(3.0), flow_ba=_flow(3.0)).any()


def test_variant_table_has_a_uniform_signature():
    flow_ab, flow_ba = _flow(-3.0), _flow(3.0)
    disocc = OCCLUSION_MASKS["disocclusion"](flow_ab=flow_ab, flow_ba=flow_ba)
    assert torch.equal(disocc, disocclusion_mask(flow=flow_ba))
    fb = OCCLUSION_MASKS["fb_check"](flow_ab=flow_ab, flow_ba=flow_ba)
    assert not fb[..., :3].any() and fb[..., 3:].all()
