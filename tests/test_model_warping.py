"""Scene-flow warping layer and hidden-state propagation (mmsf.models.warping)."""

import pytest
import torch

from mmsf.models.warping import StatePropagation, sceneflow_to_optical_flow, warp_by_sceneflow

B, H, W = 2, 12, 20
BASELINE = 0.54


def intrinsics(f=20.0):
    k = torch.tensor([[f, 0.0, W / 2], [0.0, f, H / 2], [0.0, 0.0, 1.0]])
    return k.expand(B, 3, 3).clone()


def disparity_for_depth(depth, f=20.0):
    """Normalized disparity (fraction of width) whose depth is ``depth`` metres."""
    return torch.full((B, 1, H, W), f * BASELINE / depth / W) - 1e-4 / W


def test_zero_sceneflow_warp_is_identity():
    x = torch.randn(B, 5, H, W)
    zero = torch.zeros(B, 3, H, W)
    out = warp_by_sceneflow(x, zero, disparity_for_depth(10.0), intrinsics(), baseline=BASELINE)
    torch.testing.assert_close(out, x, atol=1e-4, rtol=1e-4)


def test_lateral_sceneflow_shifts_by_focal_times_motion_over_depth():
    depth, shift_px = 10.0, 2
    sf = torch.zeros(B, 3, H, W)
    sf[:, 0] = shift_px * depth / 20.0  # fx * sx / Z = 2 px to the right
    x = torch.randn(B, 3, H, W)
    out = warp_by_sceneflow(x, sf, disparity_for_depth(depth), intrinsics(), baseline=BASELINE)
    torch.testing.assert_close(out[..., : W - shift_px], x[..., shift_px:], atol=1e-3, rtol=1e-3)
    assert (out[..., W - shift_px:] == 0).all()  # sampled from outside: zeroed by the validity mask
    flow = sceneflow_to_optical_flow(sf, disparity_for_depth(depth), intrinsics(), baseline=BASELINE)
    torch.testing.assert_close(flow[:, 0], torch.full((B, H, W), float(shift_px)), atol=1e-3, rtol=0)
    torch.testing.assert_close(flow[:, 1], torch.zeros(B, H, W), atol=1e-3, rtol=0)


@pytest.mark.parametrize("validity", ["cosine", "learned", "none"])
def test_forward_propagation_zero_flow_identity(validity):
    prop = StatePropagation(mode="forward", validity=validity, scale_flow=True)
    if prop.validity is not None:  # make the learned 1x1 conv pass everything with a positive score
        torch.nn.init.ones_(prop.validity.conv.weight)
        torch.nn.init.zeros_(prop.validity.conv.bias)
    feat = torch.randn(B, 8, H // 2, W // 2)
    align = prop.prepare(flow_full=torch.zeros(B, 2, H, W), disparity_prev_full=torch.full((B, 1, H, W), 0.1),
                         feature_prev=feat, feature_curr=feat)
    state = torch.randn(B, 6, H // 2, W // 2)
    # softmax splatting divides by (sum exp(metric) + 1e-7): exact up to ~1e-4 relative at metric -6
    torch.testing.assert_close(align(state), state, atol=1e-4, rtol=1e-4)


def test_forward_propagation_scaled_vs_released_unscaled_flow():
    flow_full = torch.zeros(B, 2, H, W)
    flow_full[:, 0] = 4.0  # 4 px at full res = 2 px at half res
    state = torch.randn(B, 3, H // 2, W // 2)
    feat = torch.ones(B, 4, H // 2, W // 2)
    kw = dict(flow_full=flow_full, disparity_prev_full=torch.full((B, 1, H, W), 0.1), feature_prev=feat,
              feature_curr=feat)
    scaled = StatePropagation(validity="none", scale_flow=True).prepare(**kw)(state)
    unscaled = StatePropagation(validity="none", scale_flow=False).prepare(**kw)(state)
    torch.testing.assert_close(scaled[..., 2:], state[..., :-2], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(unscaled[..., 4:], state[..., :-4], atol=1e-4, rtol=1e-4)


def test_reset_when_most_pixels_disoccluded_per_sample_or_batch():
    flow_full = torch.zeros(B, 2, H, W)
    flow_full[0, 0] = 1000.0  # sample 0: everything leaves the image
    feat = torch.ones(B, 4, H, W)
    state = torch.randn(B, 3, H, W)
    kw = dict(flow_full=flow_full, disparity_prev_full=torch.full((B, 1, H, W), 0.1), feature_prev=feat,
              feature_curr=feat)
    per_sample = StatePropagation(validity="none", reset_scope="sample").prepare(**kw)(state)
    assert (per_sample[0] == 0).all()
    torch.testing.assert_close(per_sample[1], state[1], atol=1e-4, rtol=1e-4)
    # Released: half of the batch's pixels still receive mass, so nothing is reset.
    batch = StatePropagation(validity="none", reset_scope="batch").prepare(**kw)(state)
    torch.testing.assert_close(batch[1], state[1], atol=1e-4, rtol=1e-4)


def test_cosine_validity_drops_mismatched_pixels():
    feat_prev = torch.ones(B, 4, H, W)
    feat_curr = torch.ones(B, 4, H, W)
    feat_curr[:, :, :, :5] = -1.0  # opposite direction: cosine -1
    align = StatePropagation(validity="cosine").prepare(
        flow_full=torch.zeros(B, 2, H, W), disparity_prev_full=torch.full((B, 1, H, W), 0.1),
        feature_prev=feat_prev, feature_curr=feat_curr)
    out = align(torch.ones(B, 2, H, W))
    assert (out[..., :5] == 0).all()
    torch.testing.assert_close(out[..., 5:], torch.ones_like(out[..., 5:]), atol=1e-4, rtol=0)


def test_backward_and_no_propagation():
    state = torch.randn(B, 3, H, W)
    feat = torch.randn(B, 4, H, W)
    none = StatePropagation(mode="none").prepare(flow_full=None, disparity_prev_full=None, feature_prev=feat,
                                                 feature_curr=feat)
    assert none(state) is state
    back = StatePropagation(mode="backward").prepare(
        flow_full=None, disparity_prev_full=None, feature_prev=feat, feature_curr=feat,
        sceneflow_backward=torch.zeros(B, 3, H, W), disparity=disparity_for_depth(5.0),
        intrinsics=intrinsics(), baseline=BASELINE)
    torch.testing.assert_close(back(state), state, atol=1e-4, rtol=1e-4)
