"""`mmsf infer --calib`: the network sees the calib file's intrinsics, rescaled to its input size.

The model is a stub that records the intrinsics it is given (no network runs), so this checks only
what ``--calib`` changes, not the output files.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import pytest
from test_eval_hand_values import NET_HW, StepCodedModel, stub_loader

from mmsf.commands import infer
from mmsf.data.formats.kitti_raw import write_calib_cam_to_cam
from mmsf.evaluation import loading
from mmsf.models import build_model
from mmsf.models.checkpoint import save_checkpoint

IMAGE_HW = (40, 100)


def _run(argv):
    parser = argparse.ArgumentParser()
    infer.add_arguments(parser)
    return infer.run(parser.parse_args([str(a) for a in argv]))


@pytest.fixture
def setup(tmp_path, monkeypatch):
    frames = tmp_path / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for i in range(5):
        cv2.imwrite(str(frames / f"{i:04d}.png"), rng.integers(0, 256, size=(*IMAGE_HW, 3), dtype=np.uint8))
    ckpt = tmp_path / "c.ckpt"
    save_checkpoint(ckpt, model=build_model("constant", disparity=0.1),
                    extra={"config": {"val_data": {"height": NET_HW[0], "width": NET_HW[1]}}})
    stub = StepCodedModel()
    monkeypatch.setattr(loading, "load_model", stub_loader(stub))
    common = ["--checkpoint", ckpt, "--images", frames, "--device", "cpu", "--quiet", "--no-flip-pp"]
    return tmp_path, common, stub.intrinsics


@pytest.mark.parametrize("calib_hw", [IMAGE_HW, (80, 200)])
def test_calib_intrinsics_reach_the_network(setup, calib_hw):
    tmp_path, common, seen = setup
    calib = tmp_path / "calib_cam_to_cam.txt"
    fx, fy = 65.0, 66.0
    write_calib_cam_to_cam(calib, k=np.array([[fx, 0, 45.0], [0, fy, 18.0], [0, 0, 1]]),
                           baseline=0.54, image_size=(calib_hw[1], calib_hw[0]))
    assert _run([*common, "--out", tmp_path / "out", "--calib", calib]) == 0
    assert len(seen) == 1  # one 5-frame window, one plain forward
    k = seen[0][0].double()
    # focal lengths scale with the size: calib -> images (W'/W), images -> network input (the corners-aligned
    # resize of the evaluation loader: (W'-1)/(W-1))
    sx = IMAGE_HW[1] / calib_hw[1] * (NET_HW[1] - 1) / (IMAGE_HW[1] - 1)
    sy = IMAGE_HW[0] / calib_hw[0] * (NET_HW[0] - 1) / (IMAGE_HW[0] - 1)
    assert k[0, 0].item() == pytest.approx(fx * sx)
    assert k[1, 1].item() == pytest.approx(fy * sy)
    assert k[2].tolist() == [0.0, 0.0, 1.0]


def test_calib_and_intrinsics_together_or_missing_are_errors(setup):
    tmp_path, common, seen = setup
    with pytest.raises(ValueError, match="either --intrinsics or --calib"):
        _run([*common, "--out", tmp_path / "o1", "--calib", tmp_path / "x.txt", "--intrinsics", "1,1,1,1"])
    with pytest.raises(FileNotFoundError, match="nowhere.txt"):
        _run([*common, "--out", tmp_path / "o2", "--calib", tmp_path / "nowhere.txt"])
    assert seen == []  # both refused before the first forward
