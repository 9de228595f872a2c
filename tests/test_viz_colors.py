"""Colour codings, error maps, pictures and .ply point clouds."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mmsf.viz import colors, figures, ply


def test_disparity_colors_shape_range_and_ramp():
    disp = np.linspace(0, 100, 60, dtype=np.float32).reshape(3, 20)
    rgb = colors.disparity_to_color(disp, max_disp=100)
    assert rgb.shape == (3, 20, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0].tolist() == [0, 0, 0]  # zero disparity: black
    assert rgb[-1, -1].tolist() == [255, 255, 255]  # max disparity: white
    invalid = np.zeros_like(disp, bool)
    assert (colors.disparity_to_color(disp, valid=invalid) == 0).all()
    with pytest.raises(ValueError, match="disparity"):
        colors.disparity_to_color(np.zeros((2, 2, 2)))


def _single(u, v, max_flow=1.0):
    return colors.flow_to_color(np.array([[[u, v]]], np.float32), max_flow=max_flow)[0, 0].astype(int)


def test_flow_wheel_directions():
    right, left, down, up = _single(1, 0), _single(-1, 0), _single(0, 1), _single(0, -1)
    assert right[0] > 200 and right[1] < 60 and right[2] < 60  # +x: red
    assert left[2] > 200 and left[0] < 60  # -x: cyan/blue
    assert down[0] > 200 and down[1] > 150 and down[2] < 60  # +y (down): yellow/orange
    assert up[2] > 200 and up[1] < 60  # -y (up): blue/violet
    assert _single(0, 0).tolist() == [255, 255, 255]  # zero flow: white
    half = _single(0.5, 0)
    assert (half >= right).all() and half.sum() > right.sum() + 200  # half magnitude: paler, same hue
    assert _single(2, 0).tolist() == [191, 0, 0]  # beyond max_flow: darkened by 0.75


def test_flow_colors_shape_and_invalid():
    flow = np.random.default_rng(0).normal(size=(5, 7, 2)).astype(np.float32)
    valid = np.ones((5, 7), bool)
    valid[0, 0] = False
    rgb = colors.flow_to_color(flow, valid=valid)
    assert rgb.shape == (5, 7, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0].tolist() == [0, 0, 0]


def test_sceneflow_lab_centre_range_and_continuity():
    zero = colors.sceneflow_to_color(np.zeros((1, 1, 3), np.float32), max_magnitude=1.0)[0, 0].astype(int)
    assert np.all(np.abs(zero - zero[0]) <= 1) and 110 <= zero[0] <= 130  # L*=50 grey
    lab = colors.sceneflow_to_lab(np.zeros((2, 2, 3)), max_magnitude=1.0)
    assert np.allclose(lab, [colors.SCENEFLOW_L_CENTRE, 0, 0])
    # continuity: a small change of the vector gives a small change of colour
    rng = np.random.default_rng(1)
    sf = rng.uniform(-1, 1, size=(50, 1, 3)).astype(np.float32)
    a = colors.sceneflow_to_color(sf, max_magnitude=2.0).astype(int)
    b = colors.sceneflow_to_color(sf + 1e-3, max_magnitude=2.0).astype(int)
    assert np.abs(a - b).max() <= 2
    # opposite x directions differ in red/green; range and shape
    plus_x = colors.sceneflow_to_color(np.array([[[1.0, 0, 0]]]), max_magnitude=1.0)[0, 0].astype(int)
    minus_x = colors.sceneflow_to_color(np.array([[[-1.0, 0, 0]]]), max_magnitude=1.0)[0, 0].astype(int)
    assert plus_x[0] > minus_x[0] and minus_x[1] > plus_x[1]
    big = colors.sceneflow_to_color(rng.normal(size=(4, 5, 3)) * 10)
    assert big.shape == (4, 5, 3) and big.dtype == np.uint8


def test_error_maps_and_pictures(tmp_path):
    gt = np.full((4, 5), 50.0, np.float32)
    est = gt.copy()
    est[0, 0] = 150.0  # min(100 / 3, 20 * 100 / 50) >= 16: darkest red; 70 px would be bin [4, 8)
    est[0, 1] = 70.0
    valid = np.ones((4, 5), bool)
    valid[3, 4] = False
    emap = figures.disparity_error_map(estimate=est, gt=gt, valid=valid)
    assert emap[0, 0].tolist() == [165, 0, 38] and emap[1, 1].tolist() == [49, 54, 149]
    assert emap[0, 1].tolist() == [244, 109, 67]
    assert emap[3, 4].tolist() == [0, 0, 0]
    fmap = figures.flow_error_map(estimate=np.zeros((4, 5, 2)), gt=np.ones((4, 5, 2)) * 10, valid=valid)
    assert fmap.shape == (4, 5, 3)
    pic = figures.side_by_side([emap, fmap, np.zeros((8, 10, 3))], labels=["a", "b", "c"])
    assert pic.shape == (4, 15, 3)
    path = tmp_path / "pic.png"
    figures.write_png(path, pic)
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert back.shape == pic.shape


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip(tmp_path, binary):
    rng = np.random.default_rng(2)
    points = rng.normal(size=(17, 3)).astype(np.float32)
    points[3] = np.nan  # dropped
    cols = rng.integers(0, 256, size=(17, 3)).astype(np.uint8)
    path = tmp_path / "cloud.ply"
    ply.write_ply(path, points=points, colors=cols, binary=binary)
    header = path.read_bytes().split(b"end_header\n")[0].decode()
    assert "element vertex 16" in header and "property uchar red" in header
    assert ("binary_little_endian" in header) == binary
    got_points, got_colors = ply.read_ply(path)
    keep = np.ones(17, bool)
    keep[3] = False
    assert got_points.shape == (16, 3)
    np.testing.assert_allclose(got_points, points[keep], rtol=1e-5, atol=1e-6)
    assert (got_colors == cols[keep]).all()


def test_depth_to_point_cloud_backprojects():
    k = np.array([[10.0, 0, 2], [0, 10.0, 1], [0, 0, 1]])
    depth = np.full((3, 4), 5.0)
    depth[0, 0] = 0.0  # dropped
    image = np.zeros((3, 4, 3), np.uint8)
    pts, cols = ply.depth_to_point_cloud(depth=depth, k=k, image=image)
    assert pts.shape == (11, 3) and cols.shape == (11, 3)
    # pixel (u=2, v=1) is the principal point: straight ahead
    assert np.allclose(pts[np.argmin(np.abs(pts[:, 0]) + np.abs(pts[:, 1]))], [0, 0, 5])
