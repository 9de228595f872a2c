"""The synthetic KITTI world, part 4: the GPS/IMU of the rig, written as KITTI's OXTS packets.

A drive's camera path (``DriveScene.camera_positions``/``camera_yaws``, world = the left camera at
frame 0, x right, y down, z forward) is placed on the earth: the world's forward axis points at a
per-drive heading (east-north-up), the first camera near latitude/longitude ``ORIGIN_LAT_LON``. The
IMU and the Velodyne sit where KITTI's rig has them (IMU behind and left of the camera, the Velodyne
above it, both mounted with small rotations), so the packets hold a slight roll and pitch although the
camera stays level. ``camera_poses`` of :mod:`mmsf.data.formats.oxts`, reading these files like any
KITTI tool does, gets back the world's own camera poses (to float64 rounding: packets and
calibrations are printed with round-trip precision).

Nothing here draws from a scene's random stream: the images do not change when packets are written.
"""

from __future__ import annotations

import math

import numpy as np

from mmsf.data.formats.oxts import (
    EARTH_RADIUS,
    OXTS_DATAFORMAT,
    OXTS_FIELDS,
    format_packet,
    format_rigid_calib,
    latlon_to_mercator,
    mercator_scale,
    mercator_to_latlon,
    rigid,
    roll_pitch_yaw,
    rot_x,
    rot_y,
    rot_z,
)
from mmsf.synth.scene import DriveScene, yaw_matrix

FRAME_DT = 0.1  # s: KITTI raw's 10 Hz
GRAVITY = 9.81  # m/s^2: the accelerometers measure specific force, so a level IMU reads +g up
ORIGIN_LAT_LON = (49.0, 8.4)  # degrees; round numbers, like the fake date, mark the data synthetic
ORIGIN_ALT = 115.0  # m
DRIVE_SPACING = 300.0  # m north between the first positions of consecutive drives
CALIB_TIME = "01-Jan-2000 00:00:00"
# Velodyne axes (x forward, y left, z up) -> camera axes (x right, y down, z forward), then a small
# mounting rotation; the IMU -> Velodyne rotation is near identity, as on KITTI's rig.
_AXES_VELO_TO_CAM = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
VELO_TO_CAM = rigid(
    rot_x(math.radians(0.45)) @ rot_y(math.radians(-0.35)) @ rot_z(math.radians(0.2)) @ _AXES_VELO_TO_CAM,
    [-0.004, -0.076, -0.272],
)
IMU_TO_VELO = rigid(
    rot_z(math.radians(0.12)) @ rot_y(math.radians(-0.08)) @ rot_x(math.radians(0.05)),
    [-0.81, 0.32, -0.8],
)
ACCURACY = (0.03, 0.02)  # pos_accuracy (m), vel_accuracy (m/s)
STATUS = (4, 12, 4, 4, 4)  # navstat, numsats, posmode, velmode, orimode: a converged RTK solution


def calib_files() -> dict[str, str]:
    """The two rigid calibration files of the date folder (KITTI's formats)."""
    return {
        "calib_imu_to_velo.txt": format_rigid_calib(IMU_TO_VELO[:3, :3], IMU_TO_VELO[:3, 3],
                                                    calib_time=CALIB_TIME),
        "calib_velo_to_cam.txt": format_rigid_calib(
            VELO_TO_CAM[:3, :3], VELO_TO_CAM[:3, 3], calib_time=CALIB_TIME,
            extra={"delta_f": "0.000000e+00 0.000000e+00", "delta_c": "0.000000e+00 0.000000e+00"}),
    }


def drive_heading(drive_number: int) -> float:
    """ENU heading (rad, 0 = east, counter-clockwise) of a drive's initial forward direction: drives
    point in well spread directions (golden-angle steps), so no axis convention hides in a test."""
    return math.remainder(0.5 + 2.39996323 * drive_number, 2.0 * math.pi)


def world_to_enu(drive_number: int) -> np.ndarray:
    """(4, 4) from the synthetic world (x right, y down, z forward) to east-north-up metres centred at
    the drive's first camera: forward -> heading h, right -> heading h - 90 deg, down -> -up."""
    h = drive_heading(drive_number)
    r = np.array([[math.sin(h), 0.0, math.cos(h)], [-math.cos(h), 0.0, math.sin(h)], [0.0, -1.0, 0.0]])
    return rigid(r, np.zeros(3))


def camera_poses_world(scene: DriveScene) -> np.ndarray:
    """(F, 4, 4) world-from-left-camera poses of the drive (= pose relative to frame 0's camera)."""
    return np.stack([rigid(yaw_matrix(float(y)), p) for p, y in zip(scene.camera_positions,
                                                                     scene.camera_yaws)])


def _rates(rotations: np.ndarray, dt: float) -> np.ndarray:
    """(F, 3) body angular rates from a sequence of (F, 3, 3) world-from-body rotations (central
    differences, one-sided at the ends)."""
    drot = np.gradient(rotations, dt, axis=0)
    omega = np.swapaxes(rotations, 1, 2) @ drot  # skew-symmetric to first order
    return 0.5 * np.stack([omega[:, 2, 1] - omega[:, 1, 2], omega[:, 0, 2] - omega[:, 2, 0],
                           omega[:, 1, 0] - omega[:, 0, 1]], axis=1)


def drive_packets(scene: DriveScene, drive_number: int) -> np.ndarray:
    """(F, 30) OXTS packets of the drive's IMU, consistent with its camera path (10 Hz)."""
    cam_from_imu = VELO_TO_CAM @ IMU_TO_VELO  # IMU coordinates -> camera coordinates
    enu_imu = world_to_enu(drive_number)[None] @ camera_poses_world(scene) @ cam_from_imu[None]
    lat0 = ORIGIN_LAT_LON[0] + math.degrees(DRIVE_SPACING * (drive_number - 1) / EARTH_RADIUS)
    lon0 = ORIGIN_LAT_LON[1]
    # The first packet's latitude sets the Mercator scale every KITTI reader uses for the whole drive.
    scale = mercator_scale(lat0)
    east0, north0 = latlon_to_mercator(lat0, lon0, scale)
    positions = enu_imu[:, :3, 3] - enu_imu[0, :3, 3]
    rotations = enu_imu[:, :3, :3]
    velocity = np.gradient(positions, FRAME_DT, axis=0)
    force = np.gradient(velocity, FRAME_DT, axis=0) + np.array([0.0, 0.0, GRAVITY])
    body_rates = _rates(rotations, FRAME_DT)
    packets = np.zeros((len(positions), len(OXTS_FIELDS)))
    for f, (pos, rot) in enumerate(zip(positions, rotations)):
        roll, pitch, yaw = roll_pitch_yaw(rot)
        lat, lon = mercator_to_latlon(east0 + pos[0], north0 + pos[1], scale)
        level = rot_z(yaw)  # the heading frame: forward/left parallel to the earth surface, up
        v_level, a_level = level.T @ velocity[f], level.T @ force[f]
        w_level = level.T @ rot @ body_rates[f]
        packets[f] = [lat, lon, ORIGIN_ALT + pos[2], roll, pitch, yaw,
                      velocity[f, 1], velocity[f, 0], v_level[0], v_level[1], velocity[f, 2],
                      *(rot.T @ force[f]), *a_level, *body_rates[f], *w_level, *ACCURACY, *STATUS]
    return packets


def drive_oxts_files(scene: DriveScene, drive_number: int, timestamps: str) -> dict[str, str]:
    """``oxts/...`` member name (relative to the drive folder) -> text: packets, timestamps, format."""
    packets = drive_packets(scene, drive_number)
    files = {f"oxts/data/{f:010d}.txt": format_packet(p) for f, p in enumerate(packets)}
    files["oxts/dataformat.txt"] = OXTS_DATAFORMAT
    files["oxts/timestamps.txt"] = timestamps
    return files
