"""Flip runs and Monodepth flip post-processing (mmsf.models.postprocess)."""

import torch
from torch import nn

from mmsf.models.outputs import SceneFlowOutput
from mmsf.models.postprocess import blend_flipped, flip_postprocess, flipped_forward


class EquivariantDummy(nn.Module):
    """Per-pixel disparity and a horizontal-gradient x flow: exactly flip-equivariant."""

    def forward(self, frames, intrinsics):
        centre = frames[:, 1:-1]
        gray = centre.mean(2, keepdim=True)
        grad_x = torch.zeros_like(gray)
        grad_x[..., 1:-1] = gray[..., 2:] - gray[..., :-2]
        sf = torch.cat([grad_x, gray, gray * 2], 2)
        return SceneFlowOutput(disparity=[0.3 * gray], sceneflow_forward=[sf], sceneflow_backward=[-sf])


class ColumnRamp(nn.Module):
    """Outputs the normalized column index whatever the input: maximally not flip-equivariant."""

    def forward(self, frames, intrinsics):
        b, t, _, h, w = frames.shape
        ramp = torch.linspace(0, 1, w).expand(b, t - 2, 1, h, w)
        sf = torch.cat([ramp, ramp, ramp], 2)
        return SceneFlowOutput(disparity=[ramp], sceneflow_forward=[sf], sceneflow_backward=[sf])


def inputs():
    frames = torch.rand(2, 4, 3, 8, 40)
    k = torch.tensor([[30.0, 0, 17.0], [0, 30.0, 4.0], [0, 0, 1]]).expand(2, 3, 3).clone()
    return frames, k


def test_equivariant_model_is_unchanged_by_postprocessing():
    frames, k = inputs()
    model = EquivariantDummy()
    ref = model(frames, k)
    flipped = flipped_forward(model, frames, k)
    pp = flip_postprocess(model, frames, k)
    for a, b, c in zip(ref.sceneflow_forward + ref.disparity, flipped.sceneflow_forward + flipped.disparity,
                       pp.sceneflow_forward + pp.disparity):
        torch.testing.assert_close(b, a)
        torch.testing.assert_close(c, a)


def test_blending_weights_follow_monodepth():
    frames, k = inputs()
    pp = flip_postprocess(ColumnRamp(), frames, k)
    w = frames.shape[-1]
    g = torch.linspace(0, 1, w)
    left = 1 - torch.clamp(20 * (g - 0.05), 0, 1)
    right = left.flip(0)
    back = g.flip(0)  # the flipped run's ramp, mirrored back
    want = right * g + left * back + (1 - left - right) * 0.5 * (g + back)
    torch.testing.assert_close(pp.disparity[0][0, 0, 0, 0], want)
    # x of scene flow is negated by the flip back; y is not.
    want_x = right * g + left * (-back) + (1 - left - right) * 0.5 * (g - back)
    torch.testing.assert_close(pp.sceneflow_forward[0][0, 0, 0, 0], want_x)
    torch.testing.assert_close(pp.sceneflow_forward[0][0, 0, 1, 0], want)
    assert left[0] == 1 and left[-1] == 0


def test_flipped_forward_flips_intrinsics():
    seen = {}

    class Spy(EquivariantDummy):
        def forward(self, frames, intrinsics):
            seen["k"] = intrinsics
            return super().forward(frames, intrinsics)

    frames, k = inputs()
    flipped_forward(Spy(), frames, k)
    assert torch.allclose(seen["k"][:, 0, 2], (40 - 1) - k[:, 0, 2])  # column u -> W-1-u


def test_blend_of_identical_maps_is_identity():
    x = torch.randn(3, 5, 17)
    torch.testing.assert_close(blend_flipped(x, x), x)
