"""Clear errors instead of tracebacks or silent acceptance: overlapping split scenes, duplicate zip members,
fine-tuning the constant baseline, a WSVD clip pickle of the wrong shape, one unreadable video in a
curation run (dropped with its reason unless strict)."""

from __future__ import annotations

import argparse
import io
import json
import pickle
import shutil
import warnings
import zipfile

import numpy as np
import pytest
from test_shard_fixtures import make_raw_tree, run_command, write_scene_list
from wsvd_fixtures import synthetic_set

from mmsf.commands import shard as shard_command
from mmsf.commands import split as split_command
from mmsf.data.acquire.extract import extract_archives
from mmsf.data.wsvd import curate as wsvd
from mmsf.data.wsvd.sources import read_clip_list

A, B, C = (f"2011_09_26_drive_000{i}_sync" for i in (1, 2, 3))


def test_split_with_overlapping_train_and_val_scenes_is_refused_by_shard(tmp_path):
    root = make_raw_tree(tmp_path / "raw", {A: 5, B: 5, C: 5})
    split = tmp_path / "split.json"
    run_command(split_command, ["--train", str(write_scene_list(tmp_path / "t.txt", [A, B])),
                                "--val", str(write_scene_list(tmp_path / "v.txt", [C])), "--root", str(root),
                                "--out", str(split)])
    manifest = json.loads(split.read_text())
    manifest["val"] = [C, B]  # edited by hand: B is now in both
    split.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=rf"split\.json: the train and val scenes overlap in 1 drive\(s\): "
                                         rf"\['{B}'\]"):
        run_command(shard_command, ["--split", str(split), "--subset", "train", "--root", str(root),
                                    "--out", str(tmp_path / "shards"), "--no-progress"])
    assert not (tmp_path / "shards").exists()


def _zip(members: list[tuple[str, bytes]]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns about a duplicate name, and writes it
        for name, data in members:
            zf.writestr(name, data)
    return buf.getvalue()


@pytest.mark.parametrize("members, message", [
    ([("d/a.txt", b"1"), ("d/a.txt", b"2")], r"refusing member 'd/a\.txt': a second member at the same path "
                                             r"as 'd/a\.txt' \(duplicate name\)"),
    ([("d/./a.txt", b"1"), ("d//a.txt", b"2")], r"a second member at the same path as 'd/\./a\.txt'"),
    ([("d/a", b"1"), ("d/a/b.txt", b"2")], r"member 'd/a/b\.txt': a path inside 'd/a', which is a file"),
    ([("d/a/b.txt", b"1"), ("d/a", b"2")], r"refusing member 'd/a': a file at a path other members use"),
])
def test_zip_members_landing_on_one_path_are_refused_before_anything_is_written(tmp_path, members, message):
    archives = tmp_path / "zips"
    archives.mkdir()
    (archives / "x.zip").write_bytes(_zip(members))
    out = tmp_path / "tree"
    with pytest.raises(ValueError, match=r"x\.zip: .*" + message):
        extract_archives(archives_dir=archives, out_root=out, progress=False)
    assert not (out / "d").exists()


def test_finetune_from_the_constant_baseline_is_refused(tmp_path):
    from train_fixtures import HEIGHT, WIDTH, tiny_finetune_config, write_kitti_shards, write_raw_shards

    from mmsf.commands import finetune
    from mmsf.evaluation.baselines import make_baseline

    constant = tmp_path / "constant.ckpt"

    kitti = write_kitti_shards(tmp_path / "kitti", ids=[0, 1], num_shards=1)
    make_baseline(kind="constant", out=constant, height=HEIGHT, width=WIDTH, preset="mmsf", seed=0,
                  kitti_shards=kitti)
    raw = write_raw_shards(tmp_path / "raw", num_clips=2, num_shards=1)
    config = tiny_finetune_config(tmp_path / "ft.yaml")
    parser = argparse.ArgumentParser()
    finetune.add_arguments(parser)
    args = parser.parse_args(["--config", str(config), "--init", str(constant), "--out",
                              str(tmp_path / "run"), "--kitti-shards", str(kitti), "--raw-shards", str(raw),
                              "--device", "cpu"])
    with pytest.raises(ValueError, match=r"constant\.ckpt: its model \(\w+\) has no trainable weights"):
        finetune.run(args)
    assert not (tmp_path / "run" / "final.ckpt").exists()


@pytest.mark.parametrize("clip, message", [
    ({"frames": np.arange(12).reshape(3, 4)}, r"'frames' must be a 1-D array of frame indices, got shape "
                                              r"\(3, 4\)"),
    ({"frames": np.array([0.5, 1.5])}, r"'frames' must be a 1-D array of frame indices, got shape \(2,\) "
                                       r"of float"),
    ({"frames": np.arange(4), "label": "yes"}, r"'label' must be an integer"),
    ({"frame_ids": np.arange(4)}, r"expected a dict with 'frames'"),
    ([0, 1, 2], r"expected a dict with 'frames', got list"),
])
def test_wsvd_pickle_of_the_wrong_shape_is_a_clear_error(tmp_path, clip, message):
    path = tmp_path / "wsvd_train_clip_frame_ids.pkl"
    path.write_bytes(pickle.dumps([{"name": "abc.f137", "clips": [{"frames": np.arange(8)}, clip]}]))
    with pytest.raises(ValueError, match=r"clip_frame_ids\.pkl: video 0 \(abc\.f137\) clip 1: " + message):
        read_clip_list(path)


def test_wsvd_pickle_single_column_frames_are_read(tmp_path):
    path = tmp_path / "c.pkl"
    path.write_bytes(pickle.dumps([{"name": "abc", "clips": [{"frames": np.arange(6).reshape(6, 1),
                                                              "label": np.int64(-1)}]}]))
    clip = read_clip_list(path)["abc"][0]
    assert clip.frames == tuple(range(6)) and clip.label == -1


@pytest.mark.parametrize("jobs", [1, 2])
def test_an_unreadable_video_is_dropped_with_its_reason(tmp_path_factory, tmp_path, jobs):
    data, _ = synthetic_set(tmp_path_factory)
    videos = tmp_path / "videos"
    videos.mkdir()
    for name in ("clean_0.mp4", "clean_1.mp4"):
        shutil.copy(data / "videos" / name, videos / name)
    (videos / "broken.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42 not really a video")
    cfg = wsvd.CurationConfig(min_width=64, min_height=40)
    report = wsvd.curate_wsvd(out_dir=tmp_path / "shards", report_path=tmp_path / "report.json", cfg=cfg,
                              videos=videos, jobs=jobs, progress=False)
    broken = [c for c in report["clips"] if c["video_id"] == "broken"]
    assert len(broken) == 1 and broken[0]["status"] == "dropped" and broken[0]["dropped_by"] == "unreadable"
    assert "broken.mp4: cannot open video" in broken[0]["reason"] and broken[0]["error"]
    assert report["dropped_by"] == {"unreadable": 1} and report["kept_clips"] == 2
    assert json.loads((tmp_path / "shards" / "index.json").read_text())["videos"] == ["clean_0", "clean_1"]
    assert (tmp_path / "report.png").is_file()
