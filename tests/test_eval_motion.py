"""``mmsf evaluate``'s ``motion`` section on a KITTI 2015 tree whose ground truth is one rigid camera
motion plus one moving box (written in the official encodings, so the PNG quantisation is in): the
reference camera motion fitted to the GT scene flow of background pixels is the true one, a prediction
equal to the ground truth scores ~0 where "everything static" scores the true step and speed, and the
section leaves every other metric as it was."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from evalpred_fixtures import run_command, write_png

from mmsf.commands import evaluate
from mmsf.data.formats import kitti2015
from mmsf.data.formats.kitti_raw import write_calib_cam_to_cam
from mmsf.data.shards.kitti2015 import write_kitti2015_shards
from mmsf.evaluation import metrics
from mmsf.evaluation.motion import MotionAccumulator, kitti_gt_sceneflow, rotation_angle_deg
from mmsf.models import build_model
from mmsf.models.checkpoint import save_checkpoint

HW = (64, 208)
K = np.array([[200.0, 0.0, 103.5], [0.0, 200.0, 31.5], [0.0, 0.0, 1.0]])
BASELINE = 0.54
ANGLE = math.radians(1.0)  # camera yaw per frame
R_TRUE = np.array([[math.cos(ANGLE), 0.0, math.sin(ANGLE)], [0.0, 1.0, 0.0],
                   [-math.sin(ANGLE), 0.0, math.cos(ANGLE)]])
T_TRUE = np.array([0.02, 0.0, -0.9])  # m: frame-t coordinates -> frame t+1 (driving forward)
BOX = (slice(20, 45), slice(80, 131))  # rows, columns of the moving object
BOX_MOTION = np.array([0.4, 0.0, 0.3])  # m per frame in frame-t axes: 5 m/s at 10 Hz
IDS = (0, 1)


def rigid_gt(idx: int) -> dict:
    """Disparities, flow and obj_map of a slanted background (8..18 m) and a box at 7 m moving by
    ``BOX_MOTION``, seen by a camera moving by (R_TRUE, T_TRUE); ``idx`` shifts the box."""
    h, w = HW
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = 8.0 + 6.0 * u / w + 4.0 * (1.0 - v / h)
    obj = np.zeros(HW, np.uint8)
    box = (BOX[0], slice(BOX[1].start + 20 * idx, BOX[1].stop + 20 * idx))
    obj[box] = 1
    z[box] = 7.0
    x = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
    moved = x + (obj > 0) * BOX_MOTION[:, None, None]
    x1 = np.einsum("ij,jhw->ihw", R_TRUE, moved) + T_TRUE[:, None, None]
    flow = np.stack([K[0, 0] * x1[0] / x1[2] + K[0, 2] - u, K[1, 1] * x1[1] / x1[2] + K[1, 2] - v], -1)
    return {"disp0": K[0, 0] * BASELINE / z, "disp1": K[0, 0] * BASELINE / x1[2], "flow": flow, "obj": obj}


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("rigid")
    train = root / "data_scene_flow" / "training"
    rng = np.random.default_rng(0)
    for idx in IDS:
        gt, name = rigid_gt(idx), f"{idx:06d}_10.png"
        for split in ("occ", "noc"):
            kitti2015.write_disp_png(train / f"disp_{split}_0" / name, gt["disp0"].astype(np.float32))
            kitti2015.write_disp_png(train / f"disp_{split}_1" / name, gt["disp1"].astype(np.float32))
            kitti2015.write_flow_png(train / f"flow_{split}" / name, gt["flow"].astype(np.float32))
        kitti2015.write_obj_map(train / "obj_map" / name, gt["obj"])
        for view in (2, 3):
            for frame in range(7, 12):
                write_png(kitti2015.multiview_image_path(root, idx, view, frame),
                          rng.integers(0, 256, size=(*HW, 3), dtype=np.uint8))
        calib = root / "data_scene_flow_calib" / "training" / "calib_cam_to_cam" / f"{idx:06d}.txt"
        calib.parent.mkdir(parents=True, exist_ok=True)
        write_calib_cam_to_cam(calib, k=K, baseline=BASELINE, image_size=(HW[1], HW[0]))
    write_kitti2015_shards(root=root, ids="all", kitti_ids=list(IDS), out_dir=root / "shards", num_shards=1,
                           progress=False)
    ckpt = root / "constant.ckpt"
    save_checkpoint(ckpt, model=build_model("constant", disparity=0.05),
                    extra={"config": {"val_data": {"height": 32, "width": 96}}})
    return {"root": root, "train": train, "shards": root / "shards", "ckpt": ckpt}


def read_frame_gt(train, idx: int) -> metrics.FrameGT:
    maps, name = {}, f"{idx:06d}_10.png"
    for key in ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1"):
        maps[key], maps[f"{key}_valid"] = kitti2015.read_disp_png(train / key / name)
    for key in ("flow_occ", "flow_noc"):
        maps[key], maps[f"{key}_valid"] = kitti2015.read_flow_png(train / key / name)
    maps["obj_map"] = kitti2015.read_obj_map(train / "obj_map" / name)
    return metrics.FrameGT(**maps)


def test_the_reference_is_the_true_camera_motion_and_the_truth_scores_zero(tree):
    acc = MotionAccumulator(fps=10.0, baseline=BASELINE)
    for idx in IDS:
        gt = read_frame_gt(tree["train"], idx)
        points, flow, valid = kitti_gt_sceneflow(gt, K, baseline=BASELINE)
        assert valid.all()
        # the ground truth itself as the prediction
        row = acc.add(f"kitti2015-{idx:06d}", gt=gt, k=K, depth=points[2],
                      sceneflow=np.moveaxis(flow, 0, -1))
        assert row["reliable"] and row["reference"]["reliable"]
        assert row["reference"]["step_m"] == pytest.approx(np.linalg.norm(T_TRUE), abs=2e-3)
        assert row["reference"]["background_residual_median_m"] < 5e-3  # PNG quantisation only
    s = acc.summary()
    pred, base = s["prediction"], s["static_baseline"]
    assert s["num_images"] == 2 and s["unreliable"] == 0 and s["fps"] == 10.0 and s["units"] == "m, m/s"
    assert pred["translation_m"] < 1e-6 and pred["rotation_deg"] < 1e-6  # the same fit on the same data
    assert pred["mask_iou"] > 0.97 and pred["mask_f1"] > 0.98
    assert pred["objects"] == 2 and pred["objects_matched"] == 2
    assert pred["speed_error_mps"] < 0.05
    # everything static: the camera error is the true step, nothing moves, every object stands still
    assert base["translation_m"] == pytest.approx(np.linalg.norm(T_TRUE), abs=3e-3)
    assert base["translation_relative"] == pytest.approx(1.0)
    assert base["rotation_deg"] == pytest.approx(rotation_angle_deg(R_TRUE), abs=0.02)
    assert base["mask_iou"] == 0.0 and base["objects_matched"] == 0
    assert base["speed_error_mps"] == pytest.approx(10 * np.linalg.norm(BOX_MOTION), abs=0.05)
    json.dumps(s, allow_nan=False)  # strict JSON: no NaN anywhere


def test_evaluate_adds_the_motion_section_and_changes_no_other_metric(tree, tmp_path):
    argv = ["--checkpoint", str(tree["ckpt"]), "--data", str(tree["shards"]), "--device", "cpu", "--quiet",
            "--runtime-repeats", "0"]
    assert run_command(evaluate, [*argv, "--out", str(tmp_path / "with.json"), "--table",
                                  str(tmp_path / "m.html")]) == 0
    assert "camera and object motion (2 images" in (tmp_path / "m.html").read_text()
    assert run_command(evaluate, [*argv, "--out", str(tmp_path / "without.json"), "--no-motion"]) == 0
    with_motion = json.loads((tmp_path / "with.json").read_text())
    without = json.loads((tmp_path / "without.json").read_text())
    motion = with_motion.pop("motion")
    assert "motion" not in without and with_motion == without
    assert motion["num_images"] == len(IDS) and "background pixels (obj_map 0)" in motion["reference"]
    # a constant disparity with zero scene flow is a static world: the prediction is the baseline
    assert motion["unreliable"] == 0
    for key in ("translation_m", "rotation_deg", "mask_iou", "speed_error_mps"):
        assert motion["prediction"][key] == pytest.approx(motion["static_baseline"][key], abs=1e-9), key
    assert motion["static_baseline"]["translation_m"] == pytest.approx(np.linalg.norm(T_TRUE), abs=3e-3)
    assert [r["key"] for r in motion["per_image"]] == [f"kitti2015-{i:06d}" for i in IDS]
