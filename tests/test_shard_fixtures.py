"""Tiny KITTI-like trees for the split / shard / loader tests (imported by them; holds no tests).

Every raw frame carries its identity in pixel (0, 0) as RGB = (frame % 256, camera (2|3), drive
number % 256), on top of noise, so a test can tell which frame a decoded image is.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from mmsf.data.formats.kitti2015 import encode_disp_png, encode_flow_png, encode_obj_map
from mmsf.data.formats.kitti_raw import write_calib_cam_to_cam

SIZE = (96, 32)  # (W, H)
K = np.array([[70.0, 0.0, 47.0], [0.0, 70.0, 15.5], [0.0, 0.0, 1.0]])


def frame_image(*, frame: int, camera: int, drive_number: int, size=SIZE, seed: int = 0) -> np.ndarray:
    """RGB uint8 (H, W, 3) noise with the identity pixel at (0, 0)."""
    w, h = size
    rng = np.random.default_rng(seed * 100003 + drive_number * 1009 + frame * 7 + camera)
    img = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    img[0, 0] = (frame % 256, camera, drive_number % 256)
    return img


def write_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    path.write_bytes(buf.tobytes())


def make_raw_tree(root: Path, drives: dict[str, int], size=SIZE) -> Path:
    """``root/<date>/calib_cam_to_cam.txt`` + ``root/<date>/<drive>/image_0{2,3}/data/*.png``."""
    for name, num_frames in drives.items():
        date, number = name[:10], int(name[17:21])
        write_calib_cam_to_cam(root / date / "calib_cam_to_cam.txt", k=K, baseline=0.54, image_size=size)
        for camera in (2, 3):
            folder = root / date / name / f"image_0{camera}"
            for frame in range(num_frames):
                img = frame_image(frame=frame, camera=camera, drive_number=number, size=size)
                write_png(folder / "data" / f"{frame:010d}.png", img)
            stamps = [f"2011-09-26 13:02:25.{frame:09d}" for frame in range(num_frames)]
            (folder / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    return root


def write_scene_list(path: Path, drives) -> Path:
    path.write_text("".join(f"{d}\n" for d in drives))
    return path


def make_kitti2015_tree(root: Path, ids, size=SIZE) -> Path:
    """data_scene_flow (GT), data_scene_flow_multiview (frames 00..20) and data_scene_flow_calib."""
    w, h = size
    train = root / "data_scene_flow" / "training"
    for idx in ids:
        rng = np.random.default_rng(idx)
        for view in (2, 3):
            for frame in range(21):
                img = frame_image(frame=frame, camera=view, drive_number=idx, size=size)
                write_png(root / "data_scene_flow_multiview" / "training" / f"image_{view}"
                          / f"{idx:06d}_{frame:02d}.png", img)
                if frame in (10, 11):
                    write_png(train / f"image_{view}" / f"{idx:06d}_{frame}.png", img)
        for name in ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1"):
            disp = rng.uniform(0.5, 200.0, size=(h, w)).astype(np.float32)
            valid = rng.random((h, w)) > 0.3
            (train / name).mkdir(parents=True, exist_ok=True)
            (train / name / f"{idx:06d}_10.png").write_bytes(encode_disp_png(disp, valid))
        for name in ("flow_occ", "flow_noc"):
            flow = rng.uniform(-300.0, 300.0, size=(h, w, 2)).astype(np.float32)
            valid = rng.random((h, w)) > 0.3
            (train / name).mkdir(parents=True, exist_ok=True)
            (train / name / f"{idx:06d}_10.png").write_bytes(encode_flow_png(flow, valid))
        (train / "obj_map").mkdir(parents=True, exist_ok=True)
        obj = rng.integers(0, 4, size=(h, w)).astype(np.uint8)
        (train / "obj_map" / f"{idx:06d}_10.png").write_bytes(encode_obj_map(obj))
        write_calib_cam_to_cam(root / "data_scene_flow_calib" / "training" / "calib_cam_to_cam"
                               / f"{idx:06d}.txt", k=K, baseline=0.54, image_size=size)
    return root


def run_command(module, argv: list[str]) -> int:
    """Run an ``mmsf.commands`` module as the CLI would (without importing every command)."""
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.run(parser.parse_args(argv))


def one_torch_thread():
    """Generator body of an autouse fixture: tiny tensor ops drown in thread-pool overhead on a
    loaded 2-core machine, so loader tests run torch single-threaded (as loader workers do)."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def make_train_shards(tmp: Path, *, train: dict[str, int], val: dict[str, int], num_shards: int) -> Path:
    """A raw tree, a split (``train`` / ``val`` drive -> frame count) and the train subset's shard set
    made by the real ``mmsf split`` and ``mmsf shard`` commands; returns the shard folder."""
    from mmsf.commands import shard as shard_command
    from mmsf.commands import split as split_command

    root = make_raw_tree(tmp / "raw", {**train, **val})
    split = tmp / "split.json"
    run_command(split_command, ["--train", str(write_scene_list(tmp / "t.txt", list(train))),
                                "--val", str(write_scene_list(tmp / "v.txt", list(val))), "--root", str(root),
                                "--out", str(split)])
    out = tmp / "shards"
    run_command(shard_command, ["--split", str(split), "--subset", "train", "--root", str(root),
                                "--out", str(out), "--shards", str(num_shards), "--no-progress"])
    return out
