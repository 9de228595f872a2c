import numpy as np
import pytest
import torch

from mmsf import geometry as g


def _k(b=2, fx=721.5, cx=609.5, cy=172.8):
    K = torch.tensor([[fx, 0, cx], [0, fx, cy], [0, 0, 1.0]])
    return K.expand(b, 3, 3).clone()


def test_project_after_backproject_is_identity():
    torch.manual_seed(0)
    depth = torch.rand(2, 1, 7, 11) * 50 + 1
    K = _k()
    coords = g.project(g.backproject(depth, K), K)
    grid = g.pixel_grid(7, 11).expand(2, -1, -1, -1)
    assert torch.allclose(coords, grid, atol=1e-3)


def test_backproject_depth_is_z():
    depth = torch.full((1, 1, 4, 5), 7.5)
    pts = g.backproject(depth, _k(1))
    assert torch.allclose(pts[:, 2], torch.full((1, 4, 5), 7.5))
    # the principal point ray is the optical axis
    K = torch.tensor([[[100.0, 0, 2], [0, 100.0, 1], [0, 0, 1]]])
    pts = g.backproject(torch.ones(1, 1, 3, 5), K)
    assert torch.allclose(pts[0, :2, 1, 2], torch.zeros(2))


def test_zero_sceneflow_gives_zero_flow():
    depth = torch.rand(2, 1, 6, 9) * 20 + 2
    flow = g.sceneflow_to_flow(torch.zeros(2, 3, 6, 9), depth, _k())
    assert flow.abs().max() < 1e-3


def test_lateral_sceneflow_gives_expected_flow():
    # a point at depth Z moving dx metres sideways moves fx*dx/Z pixels
    depth = torch.full((1, 1, 3, 4), 10.0)
    sf = torch.zeros(1, 3, 3, 4)
    sf[:, 0] = 0.5
    flow = g.sceneflow_to_flow(sf, depth, _k(1, fx=700.0))
    assert torch.allclose(flow[:, 0], torch.full((1, 3, 4), 35.0), atol=1e-3)
    assert flow[:, 1].abs().max() < 1e-3


def test_disparity_depth_roundtrip_and_clamp():
    disp = torch.tensor([[[[10.0, 50.0]]]])
    depth = g.disp_to_depth(disp, 720.0, 0.54)
    assert torch.allclose(depth, 720 * 0.54 / (disp + 1e-4))
    assert torch.allclose(g.depth_to_disp(720 * 0.54 / disp, 720.0, 0.54), disp)
    assert g.disp_to_depth(torch.zeros(1, 1, 1, 1), 720.0).item() == g.DEPTH_MAX
    # per-sample fx
    d2 = g.disp_to_depth(torch.ones(2, 1, 1, 1), torch.tensor([100.0, 200.0]), 1.0, clamp=False)
    assert torch.allclose(d2.flatten(), torch.tensor([100.0, 200.0]), rtol=1e-3)


def test_disparity_next_rule():
    disp = torch.full((1, 1, 2, 2), 20.0)
    sf_z = torch.full((1, 1, 2, 2), 1.0)
    fx, b = 700.0, 0.54
    depth = fx * b / (20.0 + 1e-4)
    expected = fx * b / (depth + 1.0)
    assert torch.allclose(g.disparity_next(disp, sf_z, fx, b), torch.full_like(disp, expected))
    assert torch.allclose(g.disparity_next(disp, torch.zeros_like(sf_z), fx, b), disp, atol=1e-3)


def test_flip_twice_is_identity():
    sf = torch.randn(2, 3, 3, 5, 7)
    assert torch.equal(g.flip_sceneflow(g.flip_sceneflow(sf)), sf)
    flipped = g.flip_sceneflow(sf)
    assert torch.equal(flipped[..., 0, :, 0], -sf[..., 0, :, -1])
    assert torch.equal(flipped[..., 1:, :, 0], sf[..., 1:, :, -1])
    K = _k(1).numpy()[0]
    assert np.allclose(g.flip_intrinsics(g.flip_intrinsics(K, 1242), 1242), K)


def test_crop_then_resize_equals_direct():
    K = np.array([[721.5, 0, 609.5], [0, 721.5, 172.8], [0, 0, 1]])
    x0, y0, cw, ch, ow, oh = 13, 5, 1224, 370, 832, 256
    got = g.resize_intrinsics(g.crop_intrinsics(K, x0, y0), (ch, cw), (oh, ow))
    sx, sy = ow / cw, oh / ch
    direct = np.array([[721.5 * sx, 0, (609.5 - x0) * sx], [0, 721.5 * sy, (172.8 - y0) * sy], [0, 0, 1]])
    assert np.allclose(got, direct)
    # a 3D point projects to the same place in the transformed image
    P = np.array([2.0, -1.0, 15.0])
    p_orig = (K @ P)[:2] / P[2]
    p_new = (got @ P)[:2] / P[2]
    assert np.allclose(p_new, [(p_orig[0] - x0) * sx, (p_orig[1] - y0) * sy])


def test_intrinsics_helpers_keep_type_and_do_not_mutate():
    K = _k(2)
    out = g.scale_intrinsics(K, 0.5, 0.25)
    assert isinstance(out, torch.Tensor) and out.shape == (2, 3, 3)
    assert K[0, 0, 0] == 721.5 and out[0, 0, 0] == 721.5 * 0.5 and out[0, 1, 2] == pytest.approx(172.8 * 0.25)
    with pytest.raises(ValueError, match="3, 3"):
        g.crop_intrinsics(np.eye(4), 1, 1)
    with pytest.raises(ValueError, match="B, 1, H, W"):
        g.backproject(torch.ones(1, 2, 3, 3), _k(1))
