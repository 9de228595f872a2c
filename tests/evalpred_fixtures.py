"""A tiny KITTI 2015 tree (GT in the official encodings, multiview frames 07..13, calib), its shard sets
and a tiny untrained checkpoint, for tests/test_evalpred_*.py."""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from mmsf.data.formats import kitti2015
from mmsf.data.formats.kitti_raw import write_calib_cam_to_cam
from mmsf.data.shards.kitti2015 import write_kitti2015_shards
from mmsf.models import build_model
from mmsf.models.checkpoint import save_checkpoint

GT_HW = (40, 100)  # original image size; the network runs at 32 x 96
NET_HW = (32, 96)
K = [[70.0, 0.0, 49.5], [0.0, 70.0, 19.5], [0.0, 0.0, 1.0]]
IDS = (3, 7)
TINY = dict(
    encoder_channels=(8, 8, 8, 8, 8), trunk_channels=(8, 8, 8), head_channels=(8, 8), max_displacement=1
)


def run_command(module, argv):
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.run(parser.parse_args(argv))


def write_png(path, rgb):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_gt(train, idx, *, rng=None, obj_columns=(30, 60)):
    """Random GT of KITTI id ``idx`` in the official encodings under ``train`` (data_scene_flow/training),
    drawn from ``rng`` (default: seeded with ``idx``); the object box spans rows 10..24, ``obj_columns``."""
    rng = np.random.default_rng(idx) if rng is None else rng
    h, w = GT_HW
    name = f"{idx:06d}_10.png"
    disp = rng.uniform(5, 30, size=(h, w)).astype(np.float32)
    disp_valid = rng.random((h, w)) > 0.3
    disp1 = (disp * rng.uniform(0.8, 1.2, size=(h, w))).astype(np.float32)
    flow = rng.uniform(-6, 6, size=(h, w, 2)).astype(np.float32)
    flow_valid = rng.random((h, w)) > 0.2
    noc = rng.random((h, w)) > 0.1
    obj = np.zeros((h, w), np.uint8)
    obj[10:25, obj_columns[0] : obj_columns[1]] = 1
    kitti2015.write_disp_png(train / "disp_occ_0" / name, disp, disp_valid)
    kitti2015.write_disp_png(train / "disp_noc_0" / name, disp, disp_valid & noc)
    kitti2015.write_disp_png(train / "disp_occ_1" / name, disp1, disp_valid)
    kitti2015.write_disp_png(train / "disp_noc_1" / name, disp1, disp_valid & noc)
    kitti2015.write_flow_png(train / "flow_occ" / name, flow, flow_valid)
    kitti2015.write_flow_png(train / "flow_noc" / name, flow, flow_valid & noc)
    kitti2015.write_obj_map(train / "obj_map" / name, obj)


def make_kitti2015_tree(root, *, last_frame: int = 11):
    """data_scene_flow (GT), data_scene_flow_multiview (frames 07..last_frame) and data_scene_flow_calib."""
    h, w = GT_HW
    for idx in IDS:
        write_gt(root / "data_scene_flow" / "training", idx)
        rng = np.random.default_rng(100 + idx)
        for view in (2, 3):
            for frame in range(7, last_frame + 1):
                img = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
                write_png(kitti2015.multiview_image_path(root, idx, view, frame), img)
        calib = root / "data_scene_flow_calib" / "training" / "calib_cam_to_cam" / f"{idx:06d}.txt"
        calib.parent.mkdir(parents=True, exist_ok=True)
        write_calib_cam_to_cam(calib, k=np.array(K), baseline=0.54, image_size=(w, h))
    return root


def make_world(root):
    """KITTI tree under ``root`` + shard sets ``shards5`` (07..11) and ``shards7`` (07..13) + checkpoint."""
    make_kitti2015_tree(root, last_frame=13)
    for name, diagnostic in (("shards5", False), ("shards7", True)):
        write_kitti2015_shards(root=root, ids="all", kitti_ids=list(IDS), out_dir=root / name, num_shards=1,
                               progress=False, diagnostic_frames=diagnostic)
    model = build_model("mmsf", **TINY)
    ckpt = root / "model.ckpt"
    extra = {"config": {"val_data": {"height": NET_HW[0], "width": NET_HW[1]}}}
    save_checkpoint(ckpt, model=model, extra=extra)
    return {"root": root, "shards5": root / "shards5", "shards7": root / "shards7", "ckpt": ckpt,
            "gt": root / "data_scene_flow" / "training"}
