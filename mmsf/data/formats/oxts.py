"""KITTI raw GPS/IMU (OXTS) packets and the rigid calibrations: camera poses of a drive.

Expected tree (KITTI raw, as ``unzip`` of the drive and calibration archives leaves it)::

    <root>/<date>/calib_cam_to_cam.txt      R_rect_00, P_rect_0N (rectified cameras)
    <root>/<date>/calib_velo_to_cam.txt     R (9), T (3): Velodyne -> unrectified camera 0
    <root>/<date>/calib_imu_to_velo.txt     R (9), T (3): IMU -> Velodyne
    <root>/<date>/<drive>/oxts/data/0000000000.txt ...   one packet of 30 values per frame
    <root>/<date>/<drive>/oxts/timestamps.txt, oxts/dataformat.txt

A packet is ``lat lon alt roll pitch yaw vn ve vf vl vu ax ay az af al au wx wy wz wf wl wu
pos_accuracy vel_accuracy navstat numsats posmode velmode orimode`` (``OXTS_DATAFORMAT``). The IMU
pose is read as the KITTI raw devkit and pykitti read it: a Mercator projection whose scale is the
cosine of the *first* packet's latitude gives east/north metres, the altitude is up, and the
orientation is ``Rz(yaw) Ry(pitch) Rx(roll)`` (IMU axes x forward, y left, z up). Camera N's pose
follows from ``T_camN_imu = T_N R_rect_00 T_cam0_velo T_velo_imu`` with ``T_N`` the translation of
rectified camera N in ``P_rect_0N = K [I | t_N]``.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from mmsf.data.formats.kitti_raw import parse_calib_file

EARTH_RADIUS = 6378137.0  # m; the equatorial radius the KITTI devkit's Mercator projection uses
OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode",
)
INTEGER_FIELDS = OXTS_FIELDS[-5:]  # flags and counts
OXTS_DATAFORMAT = """\
lat:   latitude of the oxts-unit (deg)
lon:   longitude of the oxts-unit (deg)
alt:   altitude of the oxts-unit (m)
roll:  roll angle (rad),    0 = level, positive = left side up,      range: -pi   .. +pi
pitch: pitch angle (rad),   0 = level, positive = front down,        range: -pi/2 .. +pi/2
yaw:   heading (rad),       0 = east,  positive = counter clockwise, range: -pi   .. +pi
vn:    velocity towards north (m/s)
ve:    velocity towards east (m/s)
vf:    forward velocity, i.e. parallel to earth-surface (m/s)
vl:    leftward velocity, i.e. parallel to earth-surface (m/s)
vu:    upward velocity, i.e. perpendicular to earth-surface (m/s)
ax:    acceleration in x, i.e. in direction of vehicle front (m/s^2)
ay:    acceleration in y, i.e. in direction of vehicle left (m/s^2)
az:    acceleration in z, i.e. in direction of vehicle top (m/s^2)
af:    forward acceleration (m/s^2)
al:    leftward acceleration (m/s^2)
au:    upward acceleration (m/s^2)
wx:    angular rate around x (rad/s)
wy:    angular rate around y (rad/s)
wz:    angular rate around z (rad/s)
wf:    angular rate around forward axis (rad/s)
wl:    angular rate around leftward axis (rad/s)
wu:    angular rate around upward axis (rad/s)
pos_accuracy:  velocity accuracy (north/east in m)
vel_accuracy:  velocity accuracy (north/east in m/s)
navstat:       navigation status (see navstat_to_string)
numsats:       number of satellites tracked by primary GPS receiver
posmode:       position mode of primary GPS receiver (see gps_mode_to_string)
velmode:       velocity mode of primary GPS receiver (see gps_mode_to_string)
orimode:       orientation mode of primary GPS receiver (see gps_mode_to_string)
"""
_PACKET_RE = re.compile(r"^(\d{10})\.txt$")


# ------------------------------------------------------------------------------------ rotations
def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def roll_pitch_yaw(r: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) with ``r = Rz(yaw) Ry(pitch) Rx(roll)`` (the OXTS order), pitch in [-pi/2, pi/2]."""
    pitch = math.atan2(-r[2, 0], math.hypot(r[2, 1], r[2, 2]))
    return math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])


def rigid(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) homogeneous transform from a (3, 3) rotation and a (3,) translation."""
    out = np.eye(4)
    out[:3, :3] = np.asarray(r, dtype=np.float64).reshape(3, 3)
    out[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return out


def invert_rigid(m: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms (R^T, -R^T t), exact for rotations."""
    out = np.zeros_like(m)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ m[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


# ------------------------------------------------------------------------------------- Mercator
def mercator_scale(lat_deg: float) -> float:
    return math.cos(math.radians(lat_deg))


def latlon_to_mercator(lat_deg: float, lon_deg: float, scale: float) -> tuple[float, float]:
    """(east, north) metres of the scaled Mercator projection of the KITTI devkit."""
    east = scale * math.radians(lon_deg) * EARTH_RADIUS
    north = scale * EARTH_RADIUS * math.log(math.tan(math.radians(90.0 + lat_deg) / 2.0))
    return east, north


def mercator_to_latlon(east: float, north: float, scale: float) -> tuple[float, float]:
    """Inverse of ``latlon_to_mercator``: (lat, lon) in degrees."""
    lon = math.degrees(east / (scale * EARTH_RADIUS))
    lat = math.degrees(2.0 * math.atan(math.exp(north / (scale * EARTH_RADIUS)))) - 90.0
    return lat, lon


def imu_pose(packet: np.ndarray, scale: float) -> np.ndarray:
    """(4, 4) ``T_w_imu`` of one packet: world = (east, north, up) metres of the Mercator projection."""
    east, north = latlon_to_mercator(float(packet[0]), float(packet[1]), scale)
    r = rot_z(float(packet[5])) @ rot_y(float(packet[4])) @ rot_x(float(packet[3]))
    return rigid(r, [east, north, float(packet[2])])


# ---------------------------------------------------------------------------------- file formats
def format_packet(packet: np.ndarray) -> str:
    """One packet line: floats in shortest round-trip form (so a reader gets the exact float64
    back), the five flags and counts as integers."""
    packet = np.asarray(packet, dtype=np.float64)
    if packet.shape != (len(OXTS_FIELDS),):
        raise ValueError(f"an OXTS packet has {len(OXTS_FIELDS)} values, got shape {packet.shape}")
    floats = [repr(float(v)) for v in packet[: -len(INTEGER_FIELDS)]]
    ints = [str(int(round(v))) for v in packet[-len(INTEGER_FIELDS):]]
    return " ".join(floats + ints) + "\n"


def parse_packet(text: str, name: str) -> np.ndarray:
    """(30,) float64 of one packet file's text; a malformed one raises ValueError naming ``name``."""
    values = text.split()
    if len(values) != len(OXTS_FIELDS):
        raise ValueError(f"{name}: an OXTS packet has {len(OXTS_FIELDS)} values, got {len(values)}")
    try:
        return np.array([float(v) for v in values], dtype=np.float64)
    except ValueError as err:
        raise ValueError(f"{name}: non-numeric OXTS value ({err})") from None


def format_rigid_calib(r: np.ndarray, t: np.ndarray, *, calib_time: str, extra: dict[str, str] | None = None
                       ) -> str:
    """Text of ``calib_imu_to_velo.txt`` / ``calib_velo_to_cam.txt``: ``R:`` (9, row-major), ``T:`` (3).

    Values carry 17 significant digits, so what a reader parses is the float64 the writer used.
    """
    def fmt(values) -> str:
        return " ".join(f"{float(v):.16e}" for v in np.asarray(values).ravel())

    lines = [f"calib_time: {calib_time}", f"R: {fmt(r)}", f"T: {fmt(t)}"]
    lines += [f"{key}: {value}" for key, value in (extra or {}).items()]
    return "\n".join(lines) + "\n"


def read_rigid_calib(path: str | Path) -> np.ndarray:
    """(4, 4) transform of a ``R: .. T: ..`` calibration file (source frame -> target frame)."""
    path = Path(path)
    values = parse_calib_file(path)
    for key, size in (("R", 9), ("T", 3)):
        if key not in values or values[key].size != size:
            found = values[key].size if key in values else "none"
            raise ValueError(f"{path}: key {key!r} needs {size} values, found {found}")
    return rigid(values["R"].reshape(3, 3), values["T"])


def read_packets(drive_dir: str | Path) -> np.ndarray:
    """(F, 30) packets of ``drive_dir/oxts/data/%010d.txt`` (0-based, contiguous)."""
    data = Path(drive_dir) / "oxts" / "data"
    if not data.is_dir():
        raise FileNotFoundError(f"{data}: OXTS folder missing")
    files = sorted((int(m.group(1)), p) for p in data.iterdir() if (m := _PACKET_RE.match(p.name)))
    if not files:
        raise ValueError(f"{data}: no packets")
    if [i for i, _ in files] != list(range(len(files))):
        raise ValueError(f"{data}: packets not contiguous from 0000000000.txt")
    return np.stack([parse_packet(p.read_text(encoding="utf-8"), str(p)) for _, p in files])


def camera_from_imu(calib_dir: str | Path, camera: int = 2) -> np.ndarray:
    """(4, 4) ``T_camN_imu``: IMU coordinates -> rectified camera ``camera`` coordinates."""
    calib_dir = Path(calib_dir)
    velo_imu = read_rigid_calib(calib_dir / "calib_imu_to_velo.txt")
    cam0_velo = read_rigid_calib(calib_dir / "calib_velo_to_cam.txt")
    path = calib_dir / "calib_cam_to_cam.txt"
    values = parse_calib_file(path)
    for key in ("R_rect_00", f"P_rect_0{camera}"):
        if key not in values or values[key].size != (9 if key.startswith("R") else 12):
            raise ValueError(f"{path}: missing or malformed calibration key {key!r}")
    p = values[f"P_rect_0{camera}"].reshape(3, 4)
    # P_rect_0N = K [I | t_N]: the rectified camera N sits at -t_N in rectified camera-0 coordinates.
    t_n = np.linalg.solve(p[:, :3], p[:, 3])
    rect = rigid(values["R_rect_00"].reshape(3, 3), np.zeros(3))
    return rigid(np.eye(3), t_n) @ rect @ cam0_velo @ velo_imu


def camera_poses(drive_dir: str | Path, calib_dir: str | Path | None = None, *, camera: int = 2
                 ) -> np.ndarray:
    """(F, 4, 4) pose of camera ``camera`` at every frame in the coordinates of that camera at frame 0:
    ``T_cam(0)<-cam(f)`` maps points of frame f's camera into frame 0's (the KITTI odometry pose format).

    ``calib_dir`` defaults to the drive's date folder (``drive_dir/..``).
    """
    drive_dir = Path(drive_dir)
    packets = read_packets(drive_dir)
    cam_imu = camera_from_imu(drive_dir.parent if calib_dir is None else calib_dir, camera)
    scale = mercator_scale(float(packets[0, 0]))
    world_imu = np.stack([imu_pose(p, scale) for p in packets])
    cam_world = cam_imu @ invert_rigid(world_imu[0])
    return cam_world[None] @ world_imu @ invert_rigid(cam_imu)[None]


def step_motion(poses: np.ndarray, frame: int) -> np.ndarray:
    """(4, 4) ``T_cam(f+1)<-cam(f)`` of ``camera_poses``: maps static points of frame ``frame``'s camera
    into frame ``frame + 1``'s (the motion of the scene seen by the camera, the inverse of its own)."""
    if not 0 <= frame < len(poses) - 1:
        raise ValueError(f"frame {frame} has no successor among {len(poses)} poses")
    return invert_rigid(poses[frame + 1]) @ poses[frame]
