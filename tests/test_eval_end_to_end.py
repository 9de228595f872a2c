"""evaluate, export-kitti and kitti-eval end to end with an untrained tiny model.

A tiny KITTI 2015 tree (GT, multiview frames 07..11, calib) is sharded with the real writer
(``mmsf.data.shards.kitti2015``); its ``training`` folder is also the GT that ``kitti-eval`` scores the
exported submission against, to compare with ``evaluate``.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from evalpred_fixtures import GT_HW, IDS, NET_HW, TINY, make_kitti2015_tree, run_command

from mmsf.commands import evaluate, export_kitti, kitti_eval
from mmsf.data.shards.kitti2015 import write_kitti2015_shards
from mmsf.models import build_model
from mmsf.models.checkpoint import save_checkpoint


def make_kitti2015_root(root):
    """data_scene_flow (GT), data_scene_flow_multiview (frames 07..11) and data_scene_flow_calib."""
    return make_kitti2015_tree(root, last_frame=11)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = make_kitti2015_root(tmp_path_factory.mktemp("e2e"))
    shards = root / "shards"
    write_kitti2015_shards(
        root=root, ids="all", kitti_ids=list(IDS), out_dir=shards, num_shards=2, progress=False
    )
    model = build_model("mmsf", **TINY)
    ckpt = root / "model.ckpt"
    extra = {"config": {"val_data": {"height": NET_HW[0], "width": NET_HW[1]}}}
    save_checkpoint(ckpt, model=model, extra=extra)
    return {"root": root, "shards": shards, "gt": root / "data_scene_flow" / "training", "ckpt": ckpt}


@pytest.mark.slow
def test_evaluate_export_and_kitti_eval_agree(world):
    root = world["root"]
    metrics_path = root / "metrics.json"
    common = [
        "--checkpoint",
        str(world["ckpt"]),
        "--data",
        str(world["shards"]),
        "--device",
        "cpu",
        "--quiet",
    ]
    assert (
        run_command(
            evaluate,
            [*common, "--out", str(metrics_path), "--pictures", str(root / "pics"), "--runtime-repeats", "2"],
        )
        == 0
    )
    m = json.loads(metrics_path.read_text())
    assert m["num_images"] == 2 and m["density"] == 100.0 and m["input_hw"] == list(NET_HW)
    assert len(m["checkpoint_sha256"]) == 64 and len(m["data_index_sha256"]) == 64
    assert m["config"] == {"val_data": {"height": NET_HW[0], "width": NET_HW[1]}}
    assert m["runtime"]["time_steps_per_clip"] == 3 and m["runtime"]["per_time_step_s"] > 0
    assert m["temporal_consistency"]["pixels"] > 0 and m["temporal_consistency"]["aepe_m"] >= 0
    assert m["depth"]["abs_rel"] > 0 and m["EPE"]["occ"] > 0
    assert 0 < m["occ"]["D1"]["all"] <= 100
    assert sorted(p.name for p in (root / "pics").iterdir()) == [f"kitti2015-{i:06d}.png" for i in IDS]

    sub = root / "submission"
    assert run_command(export_kitti, [*common, "--out", str(sub)]) == 0
    for folder in ("disp_0", "disp_1", "flow"):
        assert sorted(p.name for p in (sub / folder).iterdir()) == [f"{i:06d}_10.png" for i in IDS]
        img = cv2.imread(str(sub / folder / f"{IDS[0]:06d}_10.png"), cv2.IMREAD_UNCHANGED)
        assert img.dtype == np.uint16 and img.shape[:2] == GT_HW
    disp0 = cv2.imread(str(sub / "disp_0" / f"{IDS[0]:06d}_10.png"), cv2.IMREAD_UNCHANGED)
    assert disp0.min() >= 1  # dense, never "invalid"

    ke_path = root / "kitti_eval.json"
    assert (
        run_command(
            kitti_eval, ["--gt", str(world["gt"]), "--pred", str(sub), "--out", str(ke_path), "--quiet"]
        )
        == 0
    )
    ke = json.loads(ke_path.read_text())
    for split in ("occ", "noc"):
        for metric in ("D1", "D2", "Fl", "SF"):
            a, b = m["counts"][split][metric]["all"], ke["counts"][split][metric]["all"]
            assert a["pixels"] == b["pixels"]
            # only pixels within the 1/256 px (1/64 px for flow) quantisation of the threshold may differ
            assert abs(a["errors"] - b["errors"]) <= max(3, a["pixels"] // 500), (split, metric, a, b)
