"""Coloured point clouds as Stanford ``.ply`` (``x y z`` float32, ``red green blue`` uint8).

Binary little-endian by default (compact, read by MeshLab, Open3D, CloudCompare, Blender); ASCII on
request. ``read_ply`` reads back both flavours as written here (for tests and quick inspection).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mmsf.utils.io import atomic_path

_VERTEX_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
)


def _header(count: int, fmt: str) -> bytes:
    lines = [
        "ply",
        f"format {fmt} 1.0",
        "comment written by mmsf",
        f"element vertex {count}",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "end_header",
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


def write_ply(path: str | Path, *, points: np.ndarray, colors: np.ndarray, binary: bool = True) -> None:
    """Write ``points`` ``(N, 3)`` (metres) with ``colors`` ``(N, 3)`` uint8 RGB atomically.
    Non-finite points are dropped."""
    points = np.asarray(points)
    colors = np.asarray(colors)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{path}: points must be (N, 3), got {points.shape}")
    if colors.shape != points.shape:
        raise ValueError(f"{path}: colors must be (N, 3) like points {points.shape}, got {colors.shape}")
    keep = np.isfinite(points).all(axis=1)
    points, colors = points[keep].astype(np.float32), np.clip(colors[keep], 0, 255).astype(np.uint8)
    vertices = np.empty(len(points), dtype=_VERTEX_DTYPE)
    for i, name in enumerate(("x", "y", "z")):
        vertices[name] = points[:, i]
    for i, name in enumerate(("red", "green", "blue")):
        vertices[name] = colors[:, i]
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        if binary:
            fh.write(_header(len(vertices), "binary_little_endian"))
            fh.write(vertices.tobytes())
        else:
            fh.write(_header(len(vertices), "ascii"))
            body = "".join(
                f"{p[0]:.6g} {p[1]:.6g} {p[2]:.6g} {c[0]} {c[1]} {c[2]}\n" for p, c in zip(points, colors)
            )
            fh.write(body.encode("ascii"))


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a file written by ``write_ply``: (points (N, 3) float32, colors (N, 3) uint8)."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    header = data[:end].decode("ascii").splitlines()
    fmt = next((line.split()[1] for line in header if line.startswith("format ")), None)
    count = next((int(line.split()[2]) for line in header if line.startswith("element vertex ")), None)
    if fmt is None or count is None:
        raise ValueError(f"{path}: PLY header lacks 'format' or 'element vertex'")
    body = data[end + len(b"end_header\n") :]
    if fmt == "binary_little_endian":
        if len(body) != count * _VERTEX_DTYPE.itemsize:
            raise ValueError(f"{path}: expected {count} vertices, body has {len(body)} bytes")
        vertices = np.frombuffer(body, dtype=_VERTEX_DTYPE)
        points = np.stack([vertices[n] for n in ("x", "y", "z")], axis=1)
        colors = np.stack([vertices[n] for n in ("red", "green", "blue")], axis=1)
        return points.astype(np.float32), colors.astype(np.uint8)
    if fmt == "ascii":
        rows = np.loadtxt(body.decode("ascii").splitlines(), ndmin=2) if count else np.zeros((0, 6))
        if len(rows) != count:
            raise ValueError(f"{path}: expected {count} vertices, found {len(rows)}")
        return rows[:, :3].astype(np.float32), rows[:, 3:6].astype(np.uint8)
    raise ValueError(f"{path}: unsupported PLY format {fmt!r}")


def depth_to_point_cloud(
    *, depth: np.ndarray, k: np.ndarray, image: np.ndarray, max_depth: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth map: P = depth * K^-1 [u, v, 1] (same convention as ``mmsf.geometry``).

    Args: depth (H, W) m; k (3, 3) valid at (H, W); image (H, W, 3) uint8 RGB.
    Returns: (points (N, 3) float32, colors (N, 3) uint8) for finite depths (<= max_depth if given).
    """
    height, width = depth.shape
    if image.shape[:2] != (height, width):
        raise ValueError(f"image {image.shape[:2]} and depth {depth.shape} sizes differ")
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = np.linalg.inv(np.asarray(k, dtype=np.float64)) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    points = (rays * depth.reshape(1, -1).astype(np.float64)).T
    keep = np.isfinite(points).all(axis=1) & (depth.ravel() > 0)
    if max_depth is not None:
        keep &= depth.ravel() <= max_depth
    return points[keep].astype(np.float32), image.reshape(-1, 3)[keep].astype(np.uint8)
