"""``mmsf infer`` end to end on a rendered synthetic sequence and on a video file, both modes: the HDF5 file
read back with plain h5py holds the model's own outputs."""

from __future__ import annotations

import argparse
import json
import logging

import cv2
import h5py
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mmsf.commands import infer
from mmsf.models import build_model
from mmsf.models.checkpoint import save_checkpoint
from mmsf.models.postprocess import flip_postprocess
from mmsf.synth.render import render_image
from mmsf.synth.scene import make_drive_scene
from mmsf.utils.io import file_sha256
from mmsf.viz.ply import read_ply


def run_command(module, argv):
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.run(parser.parse_args(argv))

TINY = dict(encoder_channels=(8, 8, 8, 8, 8), trunk_channels=(8, 8, 8), head_channels=(8, 8),
            max_displacement=1)
IMAGE_HW = (48, 160)
NET_HW = (64, 96)
FRAMES = 7


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("infer")
    scene = make_drive_scene(seed=4, drive_index=1, num_frames=FRAMES, anchor_frames=(3,), height=IMAGE_HW[0],
                             width=IMAGE_HW[1])
    seq = root / "seq"
    seq.mkdir()
    images = [render_image(scene, i, right=False) for i in range(FRAMES)]
    for i, image in enumerate(images):
        assert cv2.imwrite(str(seq / f"{i:06d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    torch.manual_seed(0)
    model = build_model("mmsf", **TINY).eval()
    ckpt = root / "model.ckpt"
    config = {"val_data": {"height": NET_HW[0], "width": NET_HW[1]}}
    save_checkpoint(ckpt, model=model, extra={"config": config})
    k = scene.k
    intrinsics = f"{k[0, 0]},{k[1, 1]},{k[0, 2]},{k[1, 2]}"
    return {"root": root, "seq": seq, "images": images, "model": model, "ckpt": ckpt, "k": k,
            "intrinsics": intrinsics}


def _argv(world, images, out, *extra):
    return ["--checkpoint", str(world["ckpt"]), "--images", str(images), "--out", str(out), "--device", "cpu",
            "--intrinsics", world["intrinsics"], "--quiet", "--precision", "fp32", *extra]


def _reference(model, images, k_image, *, mode, flip_pp, reset_every=0):
    """The model's own outputs at the image resolution: ``stream`` = one forward over the whole sequence
    (the recurrence runs through) or, with ``reset_every``, ``stream_step`` with the states dropped every
    N steps; ``window`` = the last triplet of each 5-frame clip."""
    hw = images[0].shape[:2]
    k = torch.as_tensor(k_image, dtype=torch.float32)[None].clone()
    k[:, 0] *= (NET_HW[1] - 1) / (hw[1] - 1)
    k[:, 1] *= (NET_HW[0] - 1) / (hw[0] - 1)
    frames = torch.stack([torch.from_numpy(im).permute(2, 0, 1).float() / 255 for im in images])
    frames = F.interpolate(frames, size=NET_HW, mode="bilinear", align_corners=True)[None]
    run = (lambda x: flip_postprocess(model, x, k)) if flip_pp else (lambda x: model(x, k))
    with torch.inference_mode():
        if mode == "stream" and reset_every:
            assert not flip_pp
            state, disp, sf = None, [], []
            for t in range(frames.shape[1]):
                reset = state is not None and state.steps > 0 and state.steps % reset_every == 0
                out, state = model.stream_step(frames[:, t], k, state, reset=reset)
                if out is not None:
                    disp.append(out.disparity[0][0])
                    sf.append(out.sceneflow_forward[0][0])
            disp, sf = torch.cat(disp), torch.cat(sf)
        elif mode == "stream":
            out = run(frames)
            disp, sf = out.disparity[0][0], out.sceneflow_forward[0][0]
        else:
            outs = [run(frames[:, t:t + 5]) for t in range(frames.shape[1] - 4)]
            disp = torch.cat([o.disparity[0][0, -1:] for o in outs])
            sf = torch.cat([o.sceneflow_forward[0][0, -1:] for o in outs])
    disp = F.interpolate(disp, size=hw, mode="bilinear", align_corners=True)[:, 0] * hw[1]
    sf = F.interpolate(sf, size=hw, mode="bilinear", align_corners=True).permute(0, 2, 3, 1)
    return disp.numpy(), sf.numpy()


def _check_file(path, world, images, *, mode, flip_pp, names, reset_every=0):
    ref_disp, ref_sf = _reference(world["model"], images, world["k"], mode=mode, flip_pp=flip_pp,
                                  reset_every=reset_every)
    with h5py.File(path, "r") as f:
        assert list(f["frame_names"].asstr()[:]) == names
        n = len(names)
        assert f["disparity"].shape == (n, *IMAGE_HW) and f["depth"].shape == (n, *IMAGE_HW)
        assert f["sceneflow"].shape == (n, *IMAGE_HW, 3) and f["optical_flow"].shape == (n, *IMAGE_HW, 2)
        assert f["valid"].dtype == bool and f["disparity"].chunks == (1, *IMAGE_HW)
        disp, depth, sf, flow = (f[key][:] for key in ("disparity", "depth", "sceneflow", "optical_flow"))
        np.testing.assert_allclose(disp, ref_disp, rtol=1e-3, atol=1e-3)
        np.testing.assert_allclose(sf, ref_sf, rtol=1e-3, atol=1e-3)
        fx = world["k"][0, 0]
        np.testing.assert_allclose(depth, np.clip(fx * 0.54 / (disp + 1e-4), 1e-3, 80), rtol=1e-4)
        np.testing.assert_array_equal(f["valid"][:], depth < 80)
        # the optical flow is the scene flow's projection: moving the back-projected point by sf lands there
        u, v = np.meshgrid(np.arange(IMAGE_HW[1]), np.arange(IMAGE_HW[0]))
        kk = world["k"]
        z = depth[0]
        p = np.stack([(u - kk[0, 2]) / kk[0, 0] * z, (v - kk[1, 2]) / kk[1, 1] * z, z], -1) + sf[0]
        proj = np.stack([kk[0, 0] * p[..., 0] / p[..., 2] + kk[0, 2] - u, kk[1, 1] * p[..., 1] / p[..., 2]
                         + kk[1, 2] - v], -1)
        np.testing.assert_allclose(flow[0], proj, rtol=1e-3, atol=2e-3)
        attrs = f.attrs
        np.testing.assert_allclose(attrs["intrinsics"], world["k"])
        assert list(attrs["network_hw"]) == list(NET_HW) and attrs["mode"] == mode
        assert attrs["checkpoint_sha256"] == file_sha256(world["ckpt"]) and attrs["preset"] == "mmsf"
        assert attrs["baseline"] == pytest.approx(0.54) and attrs["mmsf_version"]
        assert json.loads(attrs["units"])["depth"] == "m"


@pytest.mark.parametrize("mode", ["stream", "window"])
def test_infer_synthetic_sequence_both_modes(world, tmp_path, mode):
    out = tmp_path / mode
    flip = mode == "window"  # one mode with, one without flip post-processing
    extra = ["--mode", mode, "--pictures", "--ply", "--reset-every", "0"] + ([] if flip else ["--no-flip-pp"])
    assert run_command(infer, _argv(world, world["seq"], out, *extra)) == 0
    first = 1 if mode == "stream" else 3
    names = [f"{i:06d}.png" for i in range(first, FRAMES - 1)]
    _check_file(out / "predictions.h5", world, world["images"], mode=mode, flip_pp=flip, names=names)
    assert sorted(p.name for p in out.iterdir()) == ["pictures", "pointclouds", "predictions.h5"]
    pictures = sorted(p.name for p in (out / "pictures").iterdir())
    assert pictures == [f"{i:06d}.png" for i in range(first, FRAMES - 1)]
    panel = cv2.imread(str(out / "pictures" / pictures[0]))
    assert panel.shape == (2 * IMAGE_HW[0], 2 * IMAGE_HW[1], 3)
    points, colours = read_ply(out / "pointclouds" / f"{first:06d}.ply")
    assert points.shape[1] == 3 and len(points) == len(colours) > 0


@pytest.mark.parametrize("mode", ["stream", "window"])
def test_infer_video_file_both_modes(world, tmp_path, mode):
    video = tmp_path / "drive.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, IMAGE_HW[::-1])
    assert writer.isOpened()
    for image in world["images"]:
        writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    writer.release()
    capture = cv2.VideoCapture(str(video))
    decoded = []
    while (got := capture.read())[0]:
        decoded.append(cv2.cvtColor(got[1], cv2.COLOR_BGR2RGB))
    out = tmp_path / "out"
    assert run_command(infer, _argv(world, video, out, "--mode", mode, "--no-flip-pp", "--video")) == 0
    first = 1 if mode == "stream" else 3
    names = [f"drive.avi#{i}" for i in range(first, FRAMES - 1)]
    # the default --reset-every (3) in stream mode
    _check_file(out / "predictions.h5", world, decoded, mode=mode, flip_pp=False, names=names,
                reset_every=infer.DEFAULT_RESET_EVERY if mode == "stream" else 0)
    capture = cv2.VideoCapture(str(out / "overlay.mp4"))
    count = 0
    while (got := capture.read())[0]:
        assert got[1].shape == (2 * IMAGE_HW[0], 2 * IMAGE_HW[1], 3)
        count += 1
    assert count == len(names)


def test_auto_mode_and_preset_resolution_without_stored_config(world, tmp_path, caplog):
    ckpt = tmp_path / "imported.ckpt"
    save_checkpoint(ckpt, model=world["model"], extra={"imported_from": "released.ckpt"})
    argv = ["--checkpoint", str(ckpt), "--images", str(world["seq"] / "00000[0-2].png"), "--out",
            str(tmp_path / "o"), "--device", "cpu", "--quiet", "--no-flip-pp"]
    with caplog.at_level(logging.INFO):
        assert run_command(infer, argv) == 0
    assert "input resolution 256x832: the 'mmsf' preset's training resolution" in caplog.text
    assert "mode stream" in caplog.text  # 3 frames: only stream mode gives a result
    with h5py.File(tmp_path / "o" / "predictions.h5", "r") as f:
        assert list(f.attrs["network_hw"]) == [256, 832] and f["disparity"].shape[0] == 1


def test_an_in_the_wild_model_gets_its_convention_camera_and_says_up_to_scale(world, tmp_path, caplog):
    from mmsf.wild.camera import UP_TO_SCALE_NOTE, convention_intrinsics

    torch.manual_seed(0)
    ckpt = tmp_path / "wild.ckpt"
    save_checkpoint(ckpt, model=build_model("wild", **TINY).eval(),
                    extra={"config": {"val_data": {"height": NET_HW[0], "width": NET_HW[1]}}})
    argv = ["--checkpoint", str(ckpt), "--images", str(world["seq"]), "--out", str(tmp_path / "o"),
            "--device", "cpu", "--quiet", "--no-flip-pp"]
    with caplog.at_level(logging.INFO):
        assert run_command(infer, argv) == 0
    assert UP_TO_SCALE_NOTE in caplog.text
    with h5py.File(tmp_path / "o" / "predictions.h5", "r") as f:
        assert bool(f.attrs["up_to_scale"]) and f.attrs["scale_note"] == UP_TO_SCALE_NOTE
        # the camera translations and object speeds are in the model's unit too, and the file says so
        assert "not metres (up to scale)" in f.attrs["motion_units"]
        np.testing.assert_allclose(f.attrs["intrinsics"], convention_intrinsics(height=IMAGE_HW[0],
                                                                                width=IMAGE_HW[1]))
    # A metric model keeps the usual camera and says nothing of scale.
    assert run_command(infer, _argv(world, world["seq"], tmp_path / "m", "--no-flip-pp")) == 0
    with h5py.File(tmp_path / "m" / "predictions.h5", "r") as f:
        assert not bool(f.attrs["up_to_scale"]) and "scale_note" not in f.attrs
        assert f.attrs["motion_units"].startswith("m, m/s")


def test_ascii_ply_holds_the_same_points_as_binary(world, tmp_path):
    images = str(world["seq"] / "00000[0-2].png")
    for name, extra in (("bin", []), ("asc", ["--ascii-ply"])):
        argv = _argv(world, images, tmp_path / name, "--mode", "stream", "--no-flip-pp", "--ply", *extra)
        assert run_command(infer, argv) == 0
    (first,) = sorted((tmp_path / "bin" / "pointclouds").iterdir())
    text = (tmp_path / "asc" / "pointclouds" / first.name).read_bytes()
    assert b"format ascii 1.0" in text[:200] and b"binary" not in text[:200]
    points_b, colours_b = read_ply(first)
    points_a, colours_a = read_ply(tmp_path / "asc" / "pointclouds" / first.name)
    assert len(points_b) > 0
    np.testing.assert_allclose(points_a, points_b, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(colours_a, colours_b)
