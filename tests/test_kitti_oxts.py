"""KITTI raw OXTS packets and rigid calibrations: the synthetic world writes them in KITTI's formats and
the reader gets the world's own camera poses back."""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mmsf.data.acquire.validate import validate_drives
from mmsf.data.formats.kitti_raw import read_timestamps
from mmsf.data.formats.oxts import (
    EARTH_RADIUS,
    OXTS_FIELDS,
    camera_poses,
    imu_pose,
    mercator_scale,
    read_packets,
    read_rigid_calib,
    roll_pitch_yaw,
    rot_x,
    rot_y,
    rot_z,
    step_motion,
)
from mmsf.synth.gps_imu import camera_poses_world
from mmsf.synth.world import SynthConfig, drive_scene, plan_world, render_world

DATE = "2000_01_01"
CFG = SynthConfig(seed=2, drives=3, frames=25, kitti2015=1, height=32, width=96)


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("oxts")
    render_world(CFG, tmp / "world", progress=False)
    for archive in sorted((tmp / "world" / "raw").glob("*.zip")):
        with zipfile.ZipFile(archive) as zf:
            zf.extractall(tmp / "raw")
    return tmp / "raw"


def test_poses_read_back_from_the_files_are_the_world_camera_poses(raw):
    plan = plan_world(CFG)
    for name in plan.drives:
        scene = drive_scene(CFG, plan, name)
        got = camera_poses(raw / DATE / name)
        want = camera_poses_world(scene)
        assert got.shape == (scene.num_frames, 4, 4)
        np.testing.assert_allclose(got[:, :3, 3], want[:, :3, 3], rtol=0, atol=1e-6)  # m
        np.testing.assert_allclose(got[:, :3, :3], want[:, :3, :3], rtol=0, atol=1e-6)  # rad, small angles
        assert np.abs(got[1:, :3, 3] - got[:-1, :3, 3]).max() > 0.4  # the camera really drives
        step = step_motion(got, 3)  # frame-3 camera coordinates -> frame-4 camera coordinates
        np.testing.assert_allclose(step, np.linalg.inv(want[4]) @ want[3], atol=1e-6)


def test_packets_and_streams_follow_kitti_raw(raw):
    name = plan_world(CFG).drives[0]
    oxts = raw / DATE / name / "oxts"
    lines = (oxts / "data" / "0000000000.txt").read_text().splitlines()
    assert len(lines) == 1 and len(lines[0].split()) == 30 == len(OXTS_FIELDS)
    described = [line.split(":")[0] for line in (oxts / "dataformat.txt").read_text().splitlines()]
    assert described == list(OXTS_FIELDS)
    images = raw / DATE / name / "image_02" / "timestamps.txt"
    assert read_timestamps(oxts / "timestamps.txt") == read_timestamps(images)
    packets = read_packets(raw / DATE / name)
    assert packets.shape == (CFG.frames, 30)
    assert np.all(packets[:, -5:] == np.round(packets[:, -5:]))  # flags and counts are integers
    # The velocities agree with the positions: forward speed ~ distance per 0.1 s of the IMU track.
    scale = mercator_scale(packets[0, 0])
    track = np.stack([imu_pose(p, scale)[:3, 3] for p in packets])
    speed = np.linalg.norm(np.diff(track, axis=0), axis=1) / 0.1
    np.testing.assert_allclose(np.hypot(packets[1:-1, 8], packets[1:-1, 9]), 0.5 * (speed[1:] + speed[:-1]),
                               rtol=0.05)
    assert np.abs(packets[:, 13] - 9.81).max() < 0.5  # az: the specific force of gravity, level rig
    for calib in ("calib_imu_to_velo.txt", "calib_velo_to_cam.txt"):
        m = read_rigid_calib(raw / DATE / calib)
        np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)


def test_mercator_pose_of_a_packet():
    lat0 = 49.0
    first = np.zeros(30)
    first[:3] = (lat0, 8.4, 100.0)
    second = first.copy()
    second[0] += 1e-5
    second[2] += 2.0
    second[3:6] = (0.01, -0.02, 1.0)
    scale = mercator_scale(lat0)
    a, b = imu_pose(first, scale), imu_pose(second, scale)
    # Near the first latitude the scaled Mercator projection is metric: 1e-5 deg of latitude north.
    np.testing.assert_allclose(b[:3, 3] - a[:3, 3], [0.0, EARTH_RADIUS * math.radians(1e-5), 2.0], rtol=1e-6)
    np.testing.assert_allclose(b[:3, :3], rot_z(1.0) @ rot_y(-0.02) @ rot_x(0.01), atol=1e-15)
    assert roll_pitch_yaw(b[:3, :3]) == pytest.approx((0.01, -0.02, 1.0), abs=1e-12)


def test_validate_accepts_the_tree_with_oxts(raw):
    report = validate_drives(root=raw, drives=list(plan_world(CFG).drives), jobs=1, progress=False)
    assert report["ok"], report["problems"]


def test_malformed_packet_names_the_file(tmp_path):
    data = tmp_path / "drive" / "oxts" / "data"
    data.mkdir(parents=True)
    (data / "0000000000.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match=r"0000000000\.txt: an OXTS packet has 30 values, got 3"):
        read_packets(tmp_path / "drive")
    (data / "0000000000.txt").write_text(" ".join(["0"] * 30))
    (data / "0000000002.txt").write_text(" ".join(["0"] * 30))
    with pytest.raises(ValueError, match="not contiguous"):
        read_packets(tmp_path / "drive")
    (tmp_path / "calib.txt").write_text("calib_time: x\nR: 1 0 0 0 1 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"calib\.txt: key 'T' needs 3 values"):
        read_rigid_calib(tmp_path / "calib.txt")
