"""``mmsf synth`` writes exactly what KITTI ships: archive trees, manifests, split lists, mapping; seeded
and byte-deterministic."""

from __future__ import annotations

import argparse
import hashlib
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mmsf.commands import synth as synth_command
from mmsf.data.acquire.manifest import read_manifest
from mmsf.data.formats.kitti_raw import parse_calib_cam_to_cam, read_drive, read_image, read_timestamps
from mmsf.synth.scene import synth_intrinsics
from mmsf.synth.world import SynthConfig, plan_world, render_world

DATE = "2000_01_01"
CFG = SynthConfig(seed=1, drives=4, frames=3, kitti2015=3, height=32, width=96)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth_world")
    render_world(CFG, out, progress=False)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def test_drive_zips_unzip_into_the_kitti_raw_tree(world, tmp_path):
    plan = plan_world(CFG)
    for name, frames in zip(plan.drives, plan.frames):
        with zipfile.ZipFile(world / "raw" / f"{name}.zip") as zf:
            names = zf.namelist()
            expected = [
                f"{DATE}/{name}/{cam}/{leaf}"
                for cam in ("image_02", "image_03")
                for leaf in [f"data/{f:010d}.png" for f in range(frames)] + ["timestamps.txt"]
            ]
            expected += [f"{DATE}/{name}/oxts/data/{f:010d}.txt" for f in range(frames)]
            expected += [f"{DATE}/{name}/oxts/dataformat.txt", f"{DATE}/{name}/oxts/timestamps.txt"]
            assert names == expected  # exactly the tree, members sorted
            assert all(info.date_time == (1980, 1, 1, 0, 0, 0) for info in zf.infolist())
            assert zf.testzip() is None
            zf.extractall(tmp_path)
    with zipfile.ZipFile(world / "raw" / f"{DATE}_calib.zip") as zf:
        calibs = ("cam_to_cam", "imu_to_velo", "velo_to_cam")
        assert zf.namelist() == [f"{DATE}/calib_{n}.txt" for n in calibs]
        zf.extractall(tmp_path)
    for name, frames in zip(plan.drives, plan.frames):
        drive = read_drive(tmp_path, name)  # the raw reader accepts the extracted tree
        assert drive.frames == tuple(range(frames))
        stamps = read_timestamps(tmp_path / DATE / name / "image_02" / "timestamps.txt")
        assert len(stamps) == frames and stamps[0].startswith("2000-01-01 ")
        assert read_image(drive.left_paths[0]).shape == (CFG.height, CFG.width, 3)
    calib = parse_calib_cam_to_cam(tmp_path / DATE / "calib_cam_to_cam.txt")
    np.testing.assert_allclose(calib.k_left, synth_intrinsics(height=CFG.height, width=CFG.width), rtol=1e-6)
    assert calib.baseline == pytest.approx(0.54)
    assert calib.image_size == (CFG.width, CFG.height)


def test_intrinsics_follow_the_geometry_convention():
    from mmsf.geometry import resize_intrinsics

    k = np.array([[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
    for hw in ((375, 1242), (128, 416), (32, 96)):
        np.testing.assert_allclose(
            synth_intrinsics(height=hw[0], width=hw[1]), resize_intrinsics(k, (375, 1242), hw)
        )


@pytest.mark.parametrize("manifest, count", [("raw_manifest.tsv", 5), ("kitti2015_manifest.tsv", 3)])
def test_manifests_match_the_archives(world, manifest, count):
    assert _lines(world / manifest)[0] == "name\turl\tsize\tsha256"
    entries = read_manifest(world / manifest)
    assert len(entries) == count
    for entry in entries:
        path = world / entry.url
        assert path.name == entry.name and not Path(entry.url).is_absolute()
        assert entry.size == path.stat().st_size
        assert entry.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


def test_scene_lists_split_the_drives(world):
    plan = plan_world(CFG)
    lists = {s: _lines(world / "scenes" / f"{s}_scenes.txt") for s in ("train", "val", "excluded")}
    assert len(lists["train"]) >= 1 and len(lists["val"]) >= 1
    assert sorted(sum(lists.values(), [])) == list(plan.drives)
    mapped = {line.split()[1] for line in _lines(world / "kitti2015" / "train_mapping.txt")}
    assert mapped == set(lists["excluded"])  # KITTI 2015 scenes come from excluded drives only


def test_split_proportions():
    plan = plan_world(SynthConfig(drives=20, frames=5, kitti2015=200, height=32, width=96))
    assert (len(plan.train), len(plan.val), len(plan.excluded)) == (14, 3, 3)
    assert len(plan.kitti_scenes) == 200 and len(set(plan.kitti_scenes)) == 200
    assert min(plan.frames) == 5 and max(plan.frames) >= 21
    plan = plan_world(SynthConfig(drives=2, frames=5, kitti2015=0, height=32, width=96))
    assert (len(plan.train), len(plan.val), len(plan.excluded)) == (1, 1, 0)


def test_kitti2015_frames_are_the_raw_frames(world):
    kitti = world / "kitti2015"
    mapping = _lines(kitti / "train_mapping.txt")
    assert len(mapping) == CFG.kitti2015
    for idx, line in enumerate(mapping):
        date, drive, frame = line.split()
        assert date == DATE and len(frame) == 10
        with zipfile.ZipFile(world / "raw" / f"{drive}.zip") as zf:
            for view, cam in ((2, "image_02"), (3, "image_03")):
                for k in range(21):
                    raw = zf.read(f"{DATE}/{drive}/{cam}/data/{int(frame) - 10 + k:010d}.png")
                    mv = (
                        kitti
                        / "data_scene_flow_multiview"
                        / "training"
                        / f"image_{view}"
                        / f"{idx:06d}_{k:02d}.png"
                    )
                    assert mv.read_bytes() == raw
                    if k in (10, 11):
                        pair = kitti / "data_scene_flow" / "training" / f"image_{view}" / f"{idx:06d}_{k}.png"
                        assert pair.read_bytes() == raw


def test_kitti2015_zips_hold_the_trees(world, tmp_path):
    kitti = world / "kitti2015"
    expected_folders = {
        "data_scene_flow": {
            "image_2",
            "image_3",
            "disp_occ_0",
            "disp_occ_1",
            "disp_noc_0",
            "disp_noc_1",
            "flow_occ",
            "flow_noc",
            "obj_map",
        },
        "data_scene_flow_multiview": {"image_2", "image_3"},
        "data_scene_flow_calib": {"calib_cam_to_cam"},
    }
    for tree, folders in expected_folders.items():
        with zipfile.ZipFile(kitti / f"{tree}.zip") as zf:
            names = zf.namelist()
            assert names == sorted(names) and all(n.startswith("training/") for n in names)
            zf.extractall(tmp_path / tree)
        assert _files(tmp_path / tree) == _files(kitti / tree)
        assert {p.name for p in (kitti / tree / "training").iterdir()} == folders
    assert len(list((kitti / "data_scene_flow" / "training" / "image_2").glob("*.png"))) == 2 * CFG.kitti2015


def test_same_seed_same_bytes_other_seed_other_bytes(world, tmp_path):
    render_world(CFG, tmp_path / "again", progress=False, threads=1)  # bytes independent of threads
    first, again = _files(world), _files(tmp_path / "again")
    assert first.keys() == again.keys()
    assert [k for k in first if first[k] != again[k]] == []
    other = SynthConfig(**{**CFG.__dict__, "seed": 2})
    render_world(other, tmp_path / "other", progress=False)
    changed = _files(tmp_path / "other")
    images = [k for k in first if "_drive_" in k or "image_" in k]  # (calib is seed-independent)
    assert images and all(changed.get(k) != first[k] for k in images if k in changed)
    assert not list((world / "raw").glob(".*"))  # atomic writes leave no temp files


def test_cli_renders_and_reports(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    synth_command.add_arguments(parser)
    args = parser.parse_args(
        [
            "--out",
            str(tmp_path),
            "--drives",
            "2",
            "--frames",
            "2",
            "--kitti2015",
            "0",
            "--height",
            "16",
            "--width",
            "48",
            "--seed",
            "3",
            "--no-progress",
        ]
    )
    assert synth_command.run(args) == 0
    assert "2 drives (1 train, 1 val, 0 excluded)" in capsys.readouterr().out
    assert len(read_manifest(tmp_path / "raw_manifest.tsv")) == 3
    assert not (tmp_path / "kitti2015_manifest.tsv").exists()


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"frames": 1}, "frames"),
        ({"drives": 2, "kitti2015": 1}, "drives"),
        ({"height": 8}, "size"),
        ({"kitti2015": -1}, "kitti2015"),
    ],
)
def test_config_is_validated(bad, match):
    with pytest.raises(ValueError, match=match):
        SynthConfig(**{**CFG.__dict__, **bad})
