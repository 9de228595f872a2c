"""Camera/object motion split: analytic scenes with a known answer, the failure verdicts, the scores,
and the whole chain on the exact depth and scene flow of a tiny synthetic clip (GT from its OXTS)."""

from __future__ import annotations

import dataclasses
import math
import zipfile

import numpy as np
import pytest

from mmsf.data.formats.kitti2015 import read_obj_map
from mmsf.data.formats.oxts import camera_poses, rot_x, rot_y, rot_z, step_motion
from mmsf.evaluation.motion import (
    camera_motion_error,
    mask_scores,
    score_static_baseline,
    score_step,
    speed_errors,
)
from mmsf.inference.motion import (
    MotionSettings,
    analyse_step,
    backproject_depth,
    depth_from_disparity,
    fit_camera_motion,
    moving_regions,
    rigid_fit,
)
from mmsf.synth.oracle import oracle_clip
from mmsf.synth.world import SynthConfig, drive_scene, plan_world, render_world

H, W = 64, 208
K = np.array([[110.0, 0.0, 103.5], [0.0, 110.0, 31.5], [0.0, 0.0, 1.0]])
R_TRUE = rot_y(0.03) @ rot_x(-0.01) @ rot_z(0.005)
T_TRUE = np.array([0.12, -0.03, -0.9])  # driving forward: static points come 0.9 m closer
BOX = (slice(22, 42), slice(70, 110))  # 20 x 40 px
BOX_MOTION = np.array([0.7, 0.0, -0.4])  # m per frame in frame-t axes


def _scene(seed: int = 0):
    """A slanted depth ramp moved rigidly by (R_TRUE, T_TRUE), plus one box with its own motion."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    depth = 6.0 + 25.0 * u / W + 8.0 * v / H + np.random.default_rng(seed).uniform(0, 0.5, (H, W))
    x = backproject_depth(depth, K)
    flow = np.einsum("ij,jhw->ihw", R_TRUE, x) + T_TRUE[:, None, None] - x
    flow[:, BOX[0], BOX[1]] += (R_TRUE @ BOX_MOTION)[:, None, None]
    mask = np.zeros((H, W), bool)
    mask[BOX] = True
    return depth, x, flow, mask


def test_known_rigid_motion_and_moving_box_are_recovered_exactly():
    depth, x, flow, mask = _scene()
    step = analyse_step(depth, flow, K, fps=10.0)
    cam = step.camera
    assert cam.reliable and cam.reason == ""
    np.testing.assert_allclose(cam.rotation, R_TRUE, atol=1e-9)
    np.testing.assert_allclose(cam.translation, T_TRUE, atol=1e-9)
    assert np.array_equal(cam.moving, mask) and np.array_equal(cam.static, ~mask)
    np.testing.assert_allclose(cam.residual[:, ~mask], 0.0, atol=1e-5)
    (region,) = step.regions
    assert region.pixels == mask.sum() and region.bbox == (70, 22, 40, 20)
    assert np.array_equal(step.labels == 1, mask)
    np.testing.assert_allclose(region.mean_residual, BOX_MOTION, atol=1e-6)
    np.testing.assert_allclose(region.mean_position, x[:, mask].mean(1), atol=1e-6)
    assert region.speed == pytest.approx(10.0 * np.linalg.norm(BOX_MOTION), abs=1e-5)
    # The camera's own motion is the inverse: it drove forward ~0.9 m.
    np.testing.assert_allclose(cam.pose_change[:3, 3], -R_TRUE.T @ T_TRUE, atol=1e-9)
    assert cam.pose_change[2, 3] > 0.85
    assert cam.camera_speed(10.0) == pytest.approx(10 * np.linalg.norm(T_TRUE))
    again = analyse_step(depth, flow, K, fps=10.0)  # seeded: deterministic to the bit
    assert np.array_equal(again.camera.rotation, cam.rotation)
    arrays = step.as_arrays()
    assert arrays["region_bbox"].tolist() == [[70, 22, 40, 20]] and arrays["region_speed"].shape == (1,)
    assert analyse_step(np.full((H, W), 79.0), flow, K).as_arrays()["region_mean_position"].shape == (0, 3)
    # Speed scales with the frame rate.
    assert analyse_step(depth, flow, K, fps=20.0).regions[0].speed == pytest.approx(2 * region.speed)


def test_rigid_fit_weights_and_proper_rotation():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(50, 3)) * [5, 1, 20]
    q = p @ R_TRUE.T + T_TRUE
    q[:10] += rng.normal(size=(10, 3)) * 3  # outliers, weight 0 below
    w = np.ones(50)
    w[:10] = 0
    r, t = rigid_fit(p, q, w)
    np.testing.assert_allclose(r, R_TRUE, atol=1e-12)
    np.testing.assert_allclose(t, T_TRUE, atol=1e-12)
    flat = p.copy()
    flat[:, 1] = 0.0  # coplanar points: still a rotation, never a reflection
    r, _ = rigid_fit(flat, flat @ R_TRUE.T)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(r, R_TRUE, atol=1e-12)


def test_a_frame_where_nothing_is_static_is_flagged_not_raised():
    depth, _, flow, _ = _scene()
    noise = np.random.default_rng(0).normal(0.0, 1.0, flow.shape)  # every pixel its own motion
    step = analyse_step(depth, noise, K)
    assert not step.camera.reliable and "too few static pixels" in step.camera.reason
    far = np.full((H, W), 79.0)  # every pixel beyond max_depth: nothing to fit
    step = analyse_step(far, flow, K)
    assert not step.camera.reliable and "too few valid pixels" in step.camera.reason
    assert np.array_equal(step.camera.rotation, np.eye(3)) and not step.camera.moving.any()
    assert step.regions == ()
    nan = flow.copy()
    nan[:, :, : W - 1] = np.nan  # non-finite flow is invalid, not a crash: 64 valid pixels left
    assert not analyse_step(depth, nan, K).camera.reliable


@pytest.mark.parametrize("fps", [0.0, -10.0, math.nan, math.inf])
def test_fps_must_be_positive(fps):
    depth, x, flow, _ = _scene()
    with pytest.raises(ValueError, match="fps must be a positive"):
        analyse_step(depth, flow, K, fps=fps)
    cam = fit_camera_motion(x, flow)
    with pytest.raises(ValueError, match="fps"):
        moving_regions(cam, x, fps=fps)
    with pytest.raises(ValueError, match="fps"):
        cam.camera_speed(fps)


def test_settings_are_checked_and_regions_respect_the_minimum_area():
    with pytest.raises(ValueError, match="MotionSettings.static_threshold must be positive"):
        MotionSettings(static_threshold=0.0)
    with pytest.raises(ValueError, match="MotionSettings.min_static_fraction"):
        MotionSettings(min_static_fraction=1.5)
    depth, _, flow, _ = _scene()
    step = analyse_step(depth, flow, K, settings=MotionSettings(min_region_pixels=801))
    assert step.regions == () and step.camera.moving.sum() == 800


def test_camera_motion_error_is_the_relative_pose_error():
    e = camera_motion_error(R_TRUE, T_TRUE, R_TRUE, T_TRUE)
    assert e.translation == pytest.approx(0, abs=1e-12) and e.rotation == pytest.approx(0, abs=1e-6)
    # Static-world baseline: the error is the whole step.
    e = camera_motion_error(np.eye(3), np.zeros(3), rot_y(math.radians(2.0)), np.array([0.0, 0.0, -1.0]))
    assert e.translation == pytest.approx(1.0) and e.translation_relative == pytest.approx(1.0)
    assert e.rotation == pytest.approx(2.0)
    # A pure translation error of 5 cm along x.
    e = camera_motion_error(np.eye(3), np.array([0.05, 0.0, -1.0]), np.eye(3), np.array([0.0, 0.0, -1.0]))
    assert e.translation == pytest.approx(0.05) and e.translation_relative == pytest.approx(0.05)


def test_mask_and_speed_scores_by_hand():
    gt = np.zeros((4, 4), bool)
    gt[:2, :2] = True
    pred = np.zeros((4, 4), bool)
    pred[:2, :3] = True
    s = mask_scores(pred, gt)
    assert (s.true_positives, s.false_positives, s.false_negatives) == (4, 2, 0)
    assert s.iou == pytest.approx(4 / 6) and s.f1 == pytest.approx(8 / 10) and s.recall == 1.0
    assert math.isnan(mask_scores(np.zeros_like(gt), np.zeros_like(gt)).iou)
    labels = np.zeros((4, 4), np.int32)
    labels[:2, :3] = 1
    objects = {1: gt, 2: np.zeros_like(gt)}
    objects[2][3, 3] = True  # a second object no region covers: predicted static
    scores = speed_errors(labels, {1: 9.0}, objects, {1: 10.0, 2: 4.0})
    assert [(o.region, o.pred_speed, o.error) for o in scores.objects] == [(1, 9.0, 1.0), (0, 0.0, 4.0)]
    assert scores.mean_error == pytest.approx(2.5) and scores.matched == 1


def test_motion_from_exact_depth_and_sceneflow_of_a_synthetic_clip(tmp_path):
    cfg = SynthConfig(seed=1, drives=3, frames=3, kitti2015=1, height=H, width=W)
    render_world(cfg, tmp_path / "world", progress=False)
    for archive in sorted((tmp_path / "world" / "raw").glob("*.zip")):
        with zipfile.ZipFile(archive) as zf:
            zf.extractall(tmp_path / "raw")
    plan = plan_world(cfg)
    name, centre = plan.kitti_scenes[0]
    clip = oracle_clip(drive_scene(cfg, plan, name), centre - 1, 3)
    k = clip.k[0].numpy().astype(np.float64)
    depth = depth_from_disparity(clip.disparity[0, 0, 0], fx=k[0, 0], width=W,
                                 baseline=float(clip.baseline[0]))
    flow = clip.sceneflow_forward[0, 0].numpy()
    gt = step_motion(camera_poses(tmp_path / "raw" / "2000_01_01" / name), centre)  # from the OXTS files
    obj_map = read_obj_map(tmp_path / "world" / "kitti2015" / "data_scene_flow" / "training" / "obj_map"
                           / "000000_10.png")
    settings = MotionSettings()
    truth = dict(gt_rotation=gt[:3, :3], gt_translation=gt[:3, 3], gt_points=backproject_depth(depth, k),
                 gt_sceneflow=flow, obj_map=obj_map, fps=10.0,
                 gt_valid=(depth >= settings.min_depth) & (depth <= settings.max_depth))
    step = analyse_step(depth, flow, k, fps=10.0, settings=settings)
    cam = step.camera
    scores = score_step(cam.rotation, cam.translation, cam.moving, step.labels,
                        {r.label: r.speed for r in step.regions}, reliable=cam.reliable, **truth)
    assert cam.reliable
    assert scores.camera.translation < 1e-4  # m (float32 scene flow: ~1e-6 measured)
    assert scores.camera.rotation < 1e-3  # degrees
    assert scores.mask.iou > 0.98 and scores.speed.objects  # the clip has moving boxes
    assert all(o.error < 0.05 for o in scores.speed.objects if o.region)  # m/s
    baseline = score_static_baseline(depth.shape, **truth)
    assert baseline.camera.translation_relative == pytest.approx(1.0)
    assert baseline.mask.iou == 0.0 and baseline.speed.matched == 0
    plain = analyse_step(depth, flow, k, settings=dataclasses.replace(settings, ransac_iterations=0,
                                                                      refine_iterations=0))
    assert np.linalg.norm(plain.camera.translation - gt[:3, 3]) > 10 * scores.camera.translation


def test_picture_outlines_the_regions_and_leaves_the_rest():
    from mmsf.viz.motion import OUTLINE, draw_motion

    depth, _, flow, mask = _scene()
    step = analyse_step(depth, flow, K)
    image = np.full((H, W, 3), 90, np.uint8)
    picture = draw_motion(image, step.labels, {r.label: f"{r.speed:.1f} m/s" for r in step.regions},
                          moving=step.camera.moving)
    assert tuple(picture[BOX[0].start, BOX[1].start + 5]) == OUTLINE  # the region's border
    assert picture[30, 90, 0] > 90 and picture[30, 90, 1] < 90  # inside: tinted red
    assert np.array_equal(picture[H - 10 :, :40], image[H - 10 :, :40])  # far from it: untouched
    with pytest.raises(ValueError, match="labels"):
        draw_motion(image, step.labels[:10], {})
