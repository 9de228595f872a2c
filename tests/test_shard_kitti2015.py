"""`mmsf shard-kitti2015`: frames 07..11 + every GT map as original 16-bit PNG bytes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import webdataset as wds
from test_shard_fixtures import make_kitti2015_tree, one_torch_thread, run_command

from mmsf.commands import shard_kitti2015 as command
from mmsf.data.formats import kitti2015
from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import make_loader
from mmsf.data.shards.index import read_index, shard_urls
from mmsf.data.shards.kitti2015 import select_ids, write_kitti2015_shards

IDS = [0, 2, 5]


single_thread = pytest.fixture(autouse=True)(one_torch_thread)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("k15")
    root = make_kitti2015_tree(tmp / "kitti", IDS)
    out = tmp / "shards"
    write_kitti2015_shards(root=root, ids="all", kitti_ids=IDS, out_dir=out, num_shards=2, progress=False)
    return root, out


def test_id_selection():
    assert len(select_ids("all")) == 200 and len(select_ids("val")) == 40 and len(select_ids("train")) == 160
    assert not set(select_ids("val")) & set(select_ids("train"))


def test_plain_webdataset_sees_original_bytes(shards):
    root, out = shards
    index = read_index(out)
    assert index["kind"] == "kitti2015" and index["kitti_ids"] == IDS and index["num_samples"] == 3
    seen = set()
    for sample in wds.WebDataset(shard_urls(out), shardshuffle=False):
        meta = json.loads(sample["meta.json"])
        idx = meta["kitti_id"]
        seen.add(idx)
        assert sample["__key__"] == f"kitti2015-{idx:06d}" and meta["frames"] == [7, 8, 9, 10, 11]
        for t, frame in enumerate(meta["frames"]):
            for view, camera in (("l", 2), ("r", 3)):
                src = kitti2015.multiview_image_path(root, idx, camera, frame)
                assert sample[f"{view}{t}.png"] == src.read_bytes()
        paths = kitti2015.scene_paths(root, idx)
        for name in kitti2015.GT_NAMES:
            assert sample[f"{name}.png"] == paths[name].read_bytes()
        calib = json.loads(sample["calib.json"])
        assert calib["image_size"] == [96, 32] and calib["date"] == "unknown"
    assert seen == set(IDS)


def test_loader_keeps_16bit_gt_bit_exact(shards):
    root, out = shards
    cfg = LoaderConfig(height=32, width=96, augment=False, windows="first", shardshuffle=False)
    batches = list(make_loader(shard_urls(out), cfg))
    assert len(batches) == 3
    for batch in batches:
        idx = int(batch.keys[0].split("-")[1])
        paths = kitti2015.scene_paths(root, idx)
        gt = batch.gt
        for name in ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1"):
            disp, valid = kitti2015.read_disp_png(paths[name])
            assert torch.equal(getattr(gt, name)[0, 0], torch.from_numpy(disp))
            assert torch.equal(getattr(gt, f"{name}_valid")[0, 0], torch.from_numpy(valid))
        for name in ("flow_occ", "flow_noc"):
            flow, valid = kitti2015.read_flow_png(paths[name])
            assert torch.equal(getattr(gt, name)[0], torch.from_numpy(flow).permute(2, 0, 1))
            assert torch.equal(getattr(gt, f"{name}_valid")[0, 0], torch.from_numpy(valid))
        assert np.array_equal(gt.obj_map[0, 0].numpy(), kitti2015.read_obj_map(paths["obj_map"]))
        assert gt.flow_occ.abs().max() > 100  # values beyond 8-bit precision survived
        assert batch.frames == [(7, 8, 9, 10, 11)]
        assert torch.allclose(gt.k[0], batch.k_left[0])


def test_loader_crops_gt_like_images_without_resizing(shards):
    _, out = shards
    cfg = LoaderConfig(height=16, width=40, crop_hw=(30, 90), augment=True, flip_p=1.0, seed=3)
    for batch in make_loader(shard_urls(out), cfg):
        # GT follows the dataset crop (30x90) and then the whole-pixel scale-crop window (s >= 0.93)
        hg, wg = batch.gt.disp_occ_0.shape[-2:]
        assert batch.left.shape == (1, 5, 3, 16, 40)
        assert int(0.93 * 30) <= hg <= 30 and int(0.93 * 90) <= wg <= 90
        assert batch.gt.k[0, 0, 0] == 70.0  # original focal length: cropped, not scaled
        assert 47.0 - 6 - (90 - int(0.93 * 90)) <= batch.gt.k[0, 0, 2] <= 47.0


def test_missing_folder_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="data_scene_flow/training: folder missing"):
        run_command(command, ["--root", str(tmp_path), "--out", str(tmp_path / "o"), "--no-progress"])


def test_command_shards_the_declared_scene_count(tmp_path, capsys):
    root = make_kitti2015_tree(tmp_path / "kitti", [0, 1, 2])
    out = tmp_path / "shards"
    argv = ["--root", str(root), "--ids", "all", "--num-scenes", "3", "--out", str(out), "--no-progress"]
    with pytest.raises(ValueError, match="--shards must be >= 1, got 0"):
        run_command(command, [*argv, "--shards", "0"])
    assert not out.exists()
    assert run_command(command, [*argv, "--shards", "2"]) == 0
    assert "3 scenes in 2 shards" in capsys.readouterr().out
    index = read_index(out)
    assert index["kitti_ids"] == [0, 1, 2] and index["num_shards"] == 2
    keys = sorted(s["__key__"] for s in wds.WebDataset(shard_urls(out), shardshuffle=False))
    assert keys == [f"kitti2015-{i:06d}" for i in range(3)]
    with pytest.raises(FileNotFoundError, match="000003"):  # a declared scene that is missing
        run_command(command, [*argv[:5], "4", *argv[6:], "--shards", "2"])
