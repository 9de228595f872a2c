"""Backward-warping helpers of the self-supervised loss."""

import torch

from mmsf.geometry import pixel_grid
from mmsf.losses.warp import reconstruct, warp_right_to_left
from mmsf.ops.sampling import sample


def test_warp_right_to_left_recovers_the_left_view():
    left = torch.rand(2, 3, 6, 20, generator=torch.Generator().manual_seed(0))
    d = 3
    right = torch.zeros_like(left)
    right[..., : 20 - d] = left[..., d:]  # right pixel u sees left pixel u + d
    warped = warp_right_to_left(right, torch.full((2, 1, 6, 20), d / 20))
    assert torch.allclose(warped[..., d:], left[..., d:], atol=1e-6)
    assert warped[..., :d].abs().max() < 1e-5  # sampled outside the right image (float rounding at -1)


def test_reconstruct_identity_and_out_of_image():
    values = torch.rand(1, 3, 5, 7, generator=torch.Generator().manual_seed(1))
    grid = pixel_grid(5, 7).expand(1, -1, -1, -1)
    assert torch.allclose(reconstruct(values, grid), values, atol=1e-6)
    shifted = grid + torch.tensor([0.5, 0.0]).reshape(1, 2, 1, 1)
    out = reconstruct(values, shifted)
    assert out[..., -1].abs().max() == 0  # footprint leaves the image -> zeroed
    expected = 0.5 * (values[..., :-1] + values[..., 1:])
    assert torch.allclose(out[..., :-1], expected, atol=1e-6)
    assert torch.allclose(sample(values, shifted)[..., -1], 0.5 * values[..., -1], atol=1e-6)
