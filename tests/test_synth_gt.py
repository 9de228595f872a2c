"""The synthetic world's KITTI 2015 ground truth is exact: warping the written images with the written
GT reproduces the reference image (and a deliberately wrong GT does not), read back from the PNGs."""

from __future__ import annotations

import numpy as np
import pytest

from mmsf.data.formats import kitti2015 as k15
from mmsf.data.formats.kitti_raw import parse_calib_cam_to_cam, read_image
from mmsf.synth.render import FIRST_BOX, GROUND, scene_flow_ground_truth
from mmsf.synth.scene import CAMERA_HEIGHT, make_drive_scene
from mmsf.synth.world import SynthConfig, render_world

H, W = 64, 208
SCENES = 4


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_gt")
    render_world(
        SynthConfig(seed=0, drives=3, frames=3, kitti2015=SCENES, height=H, width=W), out, progress=False
    )
    return out / "kitti2015"


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample image (H, W, 3) at float coords; returns values (H, W, 3) and an in-bounds mask."""
    h, w = image.shape[:2]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    x0, y0 = np.clip(x0, 0, w - 2), np.clip(y0, 0, h - 2)
    ax, ay = (x - x0)[..., None], (y - y0)[..., None]
    top = image[y0, x0] * (1 - ax) + image[y0, x0 + 1] * ax
    bottom = image[y0 + 1, x0] * (1 - ax) + image[y0 + 1, x0 + 1] * ax
    return top * (1 - ay) + bottom * ay, inside


def _scene(kitti, idx):
    paths = k15.scene_paths(kitti, idx)
    img = {
        key: read_image(paths[f"image_{v}_{f}"]).astype(np.float32) / 255.0
        for key, v, f in (("l0", 2, 10), ("r0", 3, 10), ("l1", 2, 11), ("r1", 3, 11))
    }
    disp_0 = k15.read_disp_png(paths["disp_noc_0"])
    disp_1 = k15.read_disp_png(paths["disp_noc_1"])
    return img, disp_0, disp_1, k15.read_flow_png(paths["flow_noc"])


def _warp_errors(kitti, idx, *, gt_error: float) -> tuple[float, float, float]:
    """Mean abs photometric error of the disp_0, flow and disp_1 warps, each GT offset by ``gt_error`` px."""
    img, (d0, v0), (d1, v1), (flow, vf) = _scene(kitti, idx)
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    warped, inside = _bilinear(img["r0"], x - (d0 + gt_error), y)
    e_disp = np.abs(warped - img["l0"])[v0 & inside].mean()
    warped, inside = _bilinear(img["l1"], x + flow[..., 0] + gt_error, y + flow[..., 1] + gt_error)
    e_flow = np.abs(warped - img["l0"])[vf & inside].mean()
    warped, inside = _bilinear(img["r1"], x + flow[..., 0] - (d1 + gt_error), y + flow[..., 1])
    e_disp1 = np.abs(warped - img["l0"])[v1 & vf & inside].mean()
    return float(e_disp), float(e_flow), float(e_disp1)


@pytest.mark.parametrize("idx", range(SCENES))
def test_gt_warps_reproduce_the_reference_image(world, idx):
    correct = _warp_errors(world, idx, gt_error=0.0)
    wrong = _warp_errors(world, idx, gt_error=1.0)  # one pixel off
    # disp_1 is checked through the composed warp p + flow - disp_1 into the right image of t+1,
    # whose floor is about twice the others' (surfaces gain texture detail as they come closer), so
    # its wrong GT is two pixels off to keep the same 3x separation.
    wrong_disp_1 = _warp_errors(world, idx, gt_error=2.0)[2]
    bad_values = (*wrong[:2], wrong_disp_1)
    for name, ok, bad, px in zip(("disp_0", "flow", "disp_1"), correct, bad_values, (1, 1, 2)):
        assert ok < 0.03, f"{name}: warp error {ok:.4f} with the true GT"
        assert bad > 3.0 * ok, f"{name}: {px} px wrong GT gives {bad:.4f}, true GT {ok:.4f}"


def test_noc_is_a_strict_subset_of_occ(world):
    for idx in range(SCENES):
        paths = k15.scene_paths(world, idx)
        for kind, reader in (
            ("disp_{}_0", k15.read_disp_png),
            ("disp_{}_1", k15.read_disp_png),
            ("flow_{}", k15.read_flow_png),
        ):
            occ_value, occ = reader(paths[kind.format("occ")])
            noc_value, noc = reader(paths[kind.format("noc")])
            assert not np.any(noc & ~occ), kind
            assert np.count_nonzero(occ & ~noc) > 0.01 * occ.size, f"{kind}: occ and noc barely differ"
            np.testing.assert_array_equal(noc_value[noc], occ_value[noc])  # same values where both valid
            assert occ.mean() > 0.5  # everything but sky and far backdrop carries GT


@pytest.mark.parametrize("idx", range(SCENES))
def test_written_calib_explains_the_road_disparity(world, idx):
    """Read back from the files alone: on the flat road (camera CAMERA_HEIGHT above it, no pitch or roll)
    the written disparity of row v is fx b (v - cy) / (h fy) with fx, fy, cy and b of the written calib
    file, whatever formula produced them; the road fills much of every picture."""
    paths = k15.scene_paths(world, idx)
    calib = parse_calib_cam_to_cam(paths["calib"])
    assert calib.image_size == (W, H)
    np.testing.assert_allclose(calib.k_left, calib.k_right)
    fx, fy, cy = calib.k_left[0, 0], calib.k_left[1, 1], calib.k_left[1, 2]
    disp, valid = k15.read_disp_png(paths["disp_occ_0"])
    v = np.broadcast_to(np.arange(H, dtype=np.float64)[:, None], (H, W))
    road = fx * calib.baseline * (v - cy) / (CAMERA_HEIGHT * fy)
    on_road = valid & (v > cy) & (np.abs(disp - road) <= 1 / 256 + 1e-6)  # PNG quantisation: 1/256 px
    assert on_road.mean() > 0.15, f"scene {idx}: {on_road.mean():.3f} of the pixels fit the calib's road"
    # every bottom row is mostly road, so a wrong cy or fy would show up row by row
    rows = on_road[int(cy) + 8 :].mean(axis=1)
    assert np.median(rows) > 0.3, rows


def _direct_gt(frames: int = 12):
    scene = make_drive_scene(seed=5, drive_index=1, num_frames=frames, anchor_frames=(10,), height=H, width=W)
    return scene, scene_flow_ground_truth(scene, 10)


def test_ground_disparity_is_analytic():
    """On the road plane Z = h fy / (v - cy), so disp_0 = fx b (v - cy) / (h fy): exact, not fitted."""
    scene, gt = _direct_gt()
    fx, fy, cy = scene.k[0, 0], scene.k[1, 1], scene.k[1, 2]
    v = np.broadcast_to(np.arange(H, dtype=np.float64)[:, None], (H, W))
    road = (gt.surface == GROUND) & gt.disp_occ_0
    assert road.mean() > 0.2
    expected = fx * scene.baseline * (v - cy) / (CAMERA_HEIGHT * fy)
    np.testing.assert_allclose(gt.disp_0[road], expected[road], rtol=1e-4)


def test_obj_map_marks_exactly_the_moving_boxes():
    scene, gt = _direct_gt()
    moving = np.zeros_like(gt.obj_map, dtype=bool)
    for i, box in enumerate(scene.boxes):
        on_box = gt.surface == FIRST_BOX + i
        if box.instance:
            moving |= on_box
            assert np.all(gt.obj_map[on_box] == box.instance)
    np.testing.assert_array_equal(gt.obj_map > 0, moving)
    assert moving.any(), "a moving box is anchored in view at frame 10"
    # Static pixels only move with the camera; moving boxes add their own motion.
    assert gt.flow_occ[moving].any()


def test_flow_magnitudes_are_kitti_like():
    """Median |flow| scaled to 1242 px width: a few to ~30 px, as in KITTI."""
    _, gt = _direct_gt(frames=20)
    magnitude = np.hypot(gt.flow[..., 0], gt.flow[..., 1])[gt.flow_occ] * (1242 / W)
    assert 3.0 < np.median(magnitude) < 30.0
    assert np.percentile(magnitude, 95) < 200.0


def test_gt_needs_a_next_frame():
    scene, _ = _direct_gt()
    with pytest.raises(ValueError, match="frames"):
        scene_flow_ground_truth(scene, scene.num_frames - 1)
