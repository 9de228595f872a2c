"""``mmsf infer``'s camera / object motion split in ``predictions.h5`` and the pictures: the documented
datasets and shapes, values that are ``analyse_step``'s own on the file's depth and scene flow, the
frame rate, a frame where nothing is static flagged (not raised), bad ``--fps`` refused."""

from __future__ import annotations

import json
import math

import cv2
import h5py
import numpy as np
import pytest
import torch
from test_eval_hand_values import NET_HW as STUB_HW
from test_eval_hand_values import stub_loader
from test_infer_command import IMAGE_HW, _argv, run_command, world  # noqa: F401  (world: the fixture)
from torch import nn

from mmsf.commands import infer
from mmsf.evaluation import loading
from mmsf.inference.motion import analyse_step
from mmsf.inference.predictions_h5 import open_predictions
from mmsf.models import build_model
from mmsf.models.checkpoint import save_checkpoint
from mmsf.models.outputs import SceneFlowOutput

FRAME_MOTION = {"rotation": (3, 3), "translation": (3,), "pose_change": (4, 4), "camera_speed": (),
                "reliable": (), "reason": (), "valid_pixels": (), "static_pixels": (), "moving_pixels": (),
                "region_start": (), "region_count": ()}
REGION = {"frame": (), "label": (), "pixels": (), "bbox": (4,), "centroid": (2,), "mean_position": (3,),
          "mean_residual": (3,), "speed": ()}


def _check_motion_layout(f: h5py.File) -> tuple[int, int]:
    """The documented shapes (docs/predictions_h5.md); returns (frames, regions)."""
    n = f["depth"].shape[0]
    assert f["moving"].shape == (n, *IMAGE_HW) and f["moving"].dtype == bool
    assert f["motion_labels"].shape == (n, *IMAGE_HW) and f["motion_labels"].dtype == np.int32
    assert f["motion_residual"].shape == (n, *IMAGE_HW, 3) and f["motion_residual"].dtype == np.float32
    for name, shape in FRAME_MOTION.items():
        assert f["motion"][name].shape == (n, *shape), name
    m = int(f["motion/region_count"][:].sum())
    for name, shape in REGION.items():
        assert f["regions"][name].shape == (m, *shape), name
    return n, m


def test_infer_writes_the_motion_split_and_draws_it(world, tmp_path):  # noqa: F811
    out = tmp_path / "out"
    assert run_command(infer, _argv(world, world["seq"], out, "--mode", "window", "--no-flip-pp",
                                    "--pictures", "--fps", "25")) == 0
    with h5py.File(out / "predictions.h5", "r") as f:
        n, m = _check_motion_layout(f)
        assert n == 3 and m > 0 and bool(f.attrs["motion"]) and f.attrs["motion_fps"] == 25.0
        assert f.attrs["motion_units"].startswith("m, m/s") and "pose_change" in f.attrs["motion_convention"]
        assert json.loads(f.attrs["motion_settings"])["ransac_iterations"] == 256
        k = f.attrs["intrinsics"]
        for row in range(n):
            depth, sf, valid = f["depth"][row], f["sceneflow"][row], f["valid"][row]
            step = analyse_step(depth, np.moveaxis(sf, -1, 0), k, fps=25.0, valid=valid)
            np.testing.assert_allclose(f["motion/rotation"][row], step.camera.rotation, atol=1e-12)
            np.testing.assert_allclose(f["motion/translation"][row], step.camera.translation, atol=1e-12)
            np.testing.assert_allclose(f["motion/pose_change"][row] @ step.camera.scene_motion, np.eye(4),
                                       atol=1e-9)
            assert bool(f["motion/reliable"][row]) == step.camera.reliable
            np.testing.assert_array_equal(f["moving"][row], step.camera.moving)
            np.testing.assert_array_equal(f["motion_labels"][row], step.labels)
            np.testing.assert_array_equal(f["motion_residual"][row], np.moveaxis(step.camera.residual, 0, -1))
            start, count = int(f["motion/region_start"][row]), int(f["motion/region_count"][row])
            assert count == len(step.regions)
            np.testing.assert_array_equal(f["regions/frame"][start:start + count], row)
            np.testing.assert_allclose(f["regions/speed"][start:start + count],
                                       [r.speed for r in step.regions])
            np.testing.assert_array_equal(f["regions/pixels"][start:start + count],
                                          [r.pixels for r in step.regions])
        speeds = np.linalg.norm(f["regions/mean_residual"][:], axis=1) * 25.0
        np.testing.assert_allclose(f["regions/speed"][:], speeds)
    with open_predictions(out / "predictions.h5") as reader:
        assert reader.tables == ["motion", "regions"] and "motion" not in reader.keys
        assert len(reader.table("regions")["speed"]) == m and reader[0]["moving"].shape == IMAGE_HW
    assert len(list((out / "pictures").iterdir())) == n
    # the motion tile replaces the plain input: tinted where the frame's pixels move
    plain = tmp_path / "plain"
    assert run_command(infer, _argv(world, world["seq"], plain, "--mode", "window", "--no-flip-pp",
                                    "--pictures", "--no-motion")) == 0
    with h5py.File(plain / "predictions.h5", "r") as f:
        assert not bool(f.attrs["motion"]) and "motion" not in f and "moving" not in f
        np.testing.assert_array_equal(f["depth"][:], h5py.File(out / "predictions.h5", "r")["depth"][:])
    with h5py.File(out / "predictions.h5", "r") as f:
        moving = f["moving"][0]
    a = cv2.imread(str(out / "pictures" / "000003.png"))[:IMAGE_HW[0], :IMAGE_HW[1]]
    b = cv2.imread(str(plain / "pictures" / "000003.png"))[:IMAGE_HW[0], :IMAGE_HW[1]]
    changed = (a != b).any(-1)
    assert changed[moving].mean() > 0.9 if moving.any() else True
    assert changed.any()  # the caption (camera speed) differs at least


@pytest.mark.parametrize("fps", ["0", "-10", "nan", "inf"])
def test_a_frame_rate_that_is_not_positive_is_refused(world, tmp_path, fps):  # noqa: F811
    with pytest.raises(ValueError, match="--fps must be a positive frame rate"):
        run_command(infer, _argv(world, world["seq"], tmp_path / "o", f"--fps={fps}"))
    assert not (tmp_path / "o").exists()  # refused before anything runs


def test_a_sequence_shorter_than_a_clip_is_refused(world, tmp_path):  # noqa: F811
    images = str(world["seq"] / "00000[0-3].png")
    with pytest.raises(ValueError, match="need at least 5"):
        run_command(infer, _argv(world, images, tmp_path / "o", "--mode", "window"))


class NoiseFlowModel(nn.Module):
    """Disparity 0.1 of the width everywhere and a scene flow of seeded noise (0.5 m): no rigid motion
    explains more than a few pixels, so every frame's camera motion is unreliable."""

    def forward(self, frames, intrinsics):
        b, t, _, h, w = frames.shape
        gen = torch.Generator().manual_seed(0)
        disp, sf = [], []
        for s in range(4):
            hs, ws = -(-h // 2**s), -(-w // 2**s)
            disp.append(torch.full((b, t - 2, 1, hs, ws), 0.1))
            sf.append(0.5 * torch.randn((b, t - 2, 3, hs, ws), generator=gen))
        return SceneFlowOutput(disparity=disp, sceneflow_forward=sf, sceneflow_backward=[-x for x in sf])


def test_a_frame_where_nothing_is_static_is_flagged_not_raised(tmp_path, monkeypatch):
    frames = tmp_path / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for i in range(5):
        cv2.imwrite(str(frames / f"{i:04d}.png"), rng.integers(0, 256, size=(40, 100, 3), dtype=np.uint8))
    ckpt = tmp_path / "c.ckpt"
    save_checkpoint(ckpt, model=build_model("constant", disparity=0.1),
                    extra={"config": {"val_data": {"height": STUB_HW[0], "width": STUB_HW[1]}}})
    monkeypatch.setattr(loading, "load_model", stub_loader(NoiseFlowModel()))
    out = tmp_path / "out"
    argv = ["--checkpoint", ckpt, "--images", frames, "--out", out, "--device", "cpu", "--quiet",
            "--no-flip-pp", "--intrinsics", "70,70,49.5,19.5", "--pictures"]
    assert run_command(infer, [str(a) for a in argv]) == 0
    with h5py.File(out / "predictions.h5", "r") as f:
        assert f["motion/reliable"].shape == (1,) and not f["motion/reliable"][0]
        reason = f["motion/reason"].asstr()[0]
        assert reason.startswith("too few static pixels"), reason
        assert f["motion/static_pixels"][0] < 0.2 * f["motion/valid_pixels"][0]
        assert math.isfinite(f["motion/camera_speed"][0])
    assert len(list((out / "pictures").glob("*.png"))) == 1  # drawn as usual, with its caption
