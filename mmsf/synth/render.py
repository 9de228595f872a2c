"""The synthetic KITTI world, part 2: vectorised ray casting of a drive and its exact scene flow GT.

A camera ray through pixel (u, v) (pixel centres at integer coordinates, as ``mmsf.geometry``) is
``d_cam = ((u - cx) / fx, (v - cy) / fy, 1)``, so the ray parameter of a hit *is* its camera-frame
depth Z. Surfaces: the road plane, the backdrop cylinder (below its skyline), the boxes (slab test,
restricted to the pixels inside each box's projected bounding rectangle), else sky. Shading is
deferred: one texture evaluation per pixel, band-limited by the ray-differential footprint seen
from the centre of the stereo rig (so a point has the same colour in both views); pixels on
silhouettes and box creases are supersampled 2x2.

Ground truth of frame t (left view) is computed from the geometry, never from the images:
disp_0 = fx b / Z_t; the 3D point moves with its surface (static, or rigidly with its box) to t+1;
flow = its projection at t+1 minus the pixel; disp_1 = fx b / Z_{t+1} of the same point (KITTI: in
frame-t pixel coordinates). Visibility (for the "noc" maps) is exact: a ray is cast from the other
camera towards the point, and the point is visible when nothing is hit before it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from mmsf.synth.scene import CAMERA_HEIGHT, DriveScene, shade, value_noise, yaw_matrix

SKY, GROUND, BACKDROP, FIRST_BOX = -1, 0, 1, 2
GROUND_STRETCH = 0.25
# 3x3 subpixel samples (pixel units) of the anti-aliased edge pixels.
SUBPIXEL_OFFSETS = np.array(
    [(x, y) for y in (-1 / 3, 0, 1 / 3) for x in (-1 / 3, 0, 1 / 3)], dtype=np.float32
)
GT_DEPTH_MAX = 80.0  # like KITTI's LiDAR GT: surfaces farther away (and sky) carry no ground truth
VISIBLE_TOLERANCE = 2e-3  # relative depth slack of the visibility test (float32 ray casting)
MAX_FLOW = 400.0  # px; keeps every valid flow well inside the KITTI PNG range (+-512)
MAX_DISP = 250.0  # px; KITTI's disparity PNG range is [0, 256)


@dataclass(frozen=True, eq=False)
class Hits:
    """The first surface along each ray, (N,) arrays."""

    depth: np.ndarray  # float32 camera-frame depth Z of the hit (inf for sky)
    surface: np.ndarray  # int16: SKY, GROUND, BACKDROP or FIRST_BOX + box index
    face: np.ndarray  # int8 box face 0..5 = -x,+x,-y,+y,-z,+z (object frame), -1 otherwise


@dataclass(frozen=True, eq=False)
class SceneFlowGT:
    """Exact KITTI 2015-style ground truth of one frame (left view), (H, W) maps unless noted."""

    disp_0: np.ndarray  # float32 px
    disp_1: np.ndarray  # float32 px, disparity at t+1 of the point seen at each frame-t pixel
    flow: np.ndarray  # (H, W, 2) float32 [u, v] px
    disp_occ_0: np.ndarray  # bool valid masks ...
    disp_occ_1: np.ndarray
    flow_occ: np.ndarray
    disp_noc_0: np.ndarray
    disp_noc_1: np.ndarray
    flow_noc: np.ndarray
    obj_map: np.ndarray  # uint8 instance id of the moving box seen at the pixel, 0 elsewhere
    surface: np.ndarray  # int16 surface id per pixel (see Hits), for tests and debugging


@functools.lru_cache(maxsize=8)
def _pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    u = np.tile(np.arange(width, dtype=np.float32), height)
    v = np.repeat(np.arange(height, dtype=np.float32), width)
    u.flags.writeable = False
    v.flags.writeable = False
    return u, v


def _intrinsics(scene: DriveScene) -> tuple[float, float, float, float]:
    k = scene.k
    return float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])


def _world_dirs(scene: DriveScene, yaw: float, u: np.ndarray, v: np.ndarray):
    """Camera-frame (dcx, dcy; dcz = 1) and world-frame (dwx, dwy, dwz) ray directions, float32 (N,)."""
    fx, fy, cx, cy = _intrinsics(scene)
    dcx = (u - np.float32(cx)) * np.float32(1.0 / fx)
    dcy = (v - np.float32(cy)) * np.float32(1.0 / fy)
    c, s = np.float32(math.cos(yaw)), np.float32(math.sin(yaw))
    return dcx, dcy, c * dcx + s, dcy, c - s * dcx


def _skyline_top(scene: DriveScene, arc: np.ndarray) -> np.ndarray:
    """y (down) of the top of the backdrop at arc length ``arc`` (m): 5-25 m above the road."""
    m = scene.skyline
    x = arc * np.float32(m.frequency) + np.float32(m.offset[0])
    n = value_noise(x, np.full_like(x, m.offset[1]), scene.lattice)
    return np.float32(CAMERA_HEIGHT) - (5.0 + 20.0 * n)


def _box_bounds(scene: DriveScene, index: int, frame: int, origin: np.ndarray, yaw: float):
    """Pixel rectangle (u0, u1, v0, v1) holding box ``index``'s projection, or None when behind the camera."""
    box = scene.boxes[index]
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    corners = box.centres[frame] + (signs * box.half_size) @ yaw_matrix(float(box.yaws[frame])).T
    cam = (corners - origin) @ yaw_matrix(yaw)  # = R_cam^T (p - o) row-wise
    near = 0.05
    points = [cam[cam[:, 2] >= near]]
    # Clip the 12 edges against the near plane so boxes beside the camera still get a finite rectangle.
    for i in range(8):
        for j in range(i + 1, 8):
            if np.count_nonzero(signs[i] != signs[j]) == 1 and (cam[i, 2] - near) * (cam[j, 2] - near) < 0:
                a = (near - cam[i, 2]) / (cam[j, 2] - cam[i, 2])
                points.append((cam[i] + a * (cam[j] - cam[i]))[None, :])
    points = np.concatenate(points)
    if len(points) == 0:
        return None
    fx, fy, cx, cy = _intrinsics(scene)
    u = fx * points[:, 0] / points[:, 2] + cx
    v = fy * points[:, 1] / points[:, 2] + cy
    return u.min() - 1.0, u.max() + 1.0, v.min() - 1.0, v.max() + 1.0


def _candidates(bounds, u: np.ndarray, v: np.ndarray, grid: tuple[int, int] | None) -> np.ndarray:
    """Indices of the rays inside ``bounds``: slicing for a full pixel grid, a mask otherwise."""
    u0, u1, v0, v1 = bounds
    if grid is None:
        return np.flatnonzero((u >= u0) & (u <= u1) & (v >= v0) & (v <= v1))
    height, width = grid
    c0, c1 = max(int(math.ceil(u0)), 0), min(int(math.floor(u1)) + 1, width)
    r0, r1 = max(int(math.ceil(v0)), 0), min(int(math.floor(v1)) + 1, height)
    if c0 >= c1 or r0 >= r1:
        return np.zeros(0, dtype=np.int64)
    return (np.arange(r0, r1)[:, None] * width + np.arange(c0, c1)[None, :]).ravel()


def _box_local_rays(
    scene: DriveScene,
    index: int,
    frame: int,
    origin: np.ndarray,
    yaw: float,
    dcx: np.ndarray,
    dcy: np.ndarray,
):
    """Ray origin (3 floats) and directions (3 float32 arrays) in box ``index``'s object frame."""
    box = scene.boxes[index]
    box_yaw = float(box.yaws[frame])
    ol = yaw_matrix(box_yaw).T @ (origin - box.centres[frame])
    delta = yaw - box_yaw
    c, s = np.float32(math.cos(delta)), np.float32(math.sin(delta))
    return [float(x) for x in ol], (c * dcx + s, dcy, c - s * dcx)


def _slab_test(half: np.ndarray, ol, dl):
    """Entry depth (M,), entry face (M,) int8 and hit mask (M,) of rays against an axis-aligned box."""
    t_near = t_far = axis = None
    for a in range(3):
        d = dl[a]
        d = np.where(np.abs(d) < 1e-12, np.float32(1e-12), d)
        inv = np.float32(1.0) / d
        t1 = (-half[a] - ol[a]) * inv
        t2 = (half[a] - ol[a]) * inv
        lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
        if a == 0:
            t_near, t_far, axis = lo, hi, np.zeros(lo.shape, dtype=np.int8)
        else:
            later = lo > t_near
            t_near = np.where(later, lo, t_near)
            axis[later] = a
            t_far = np.minimum(t_far, hi)
    hit = (t_near <= t_far) & (t_near > 1e-3)
    # Entering along +d crosses the -half face (2a), along -d the +half face (2a + 1).
    negative = np.choose(axis, [dl[0] < 0, dl[1] < 0, dl[2] < 0])
    return t_near, (2 * axis + negative).astype(np.int8), hit


def cast_rays(
    scene: DriveScene,
    frame: int,
    *,
    origin: np.ndarray,
    yaw: float,
    u: np.ndarray,
    v: np.ndarray,
    grid: tuple[int, int] | None = None,
) -> Hits:
    """First hits of the rays of a camera at (origin (3,), yaw) through pixels (u, v) (N,) at ``frame``.

    ``grid`` = (H, W) says u, v are the full row-major pixel grid (fast box culling by slicing).
    """
    dcx, dcy, dwx, dwy, dwz = _world_dirs(scene, yaw, u, v)
    n = u.size
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(dwy > 1e-6, (CAMERA_HEIGHT - float(origin[1])) / dwy, np.inf).astype(np.float32)
    surface = np.where(np.isfinite(depth), GROUND, SKY).astype(np.int16)
    # Backdrop cylinder (the camera is inside it): far root of |q + t d|^2 = R^2 in the xz plane.
    qx = float(origin[0]) - scene.backdrop_centre[0]
    qz = float(origin[2]) - scene.backdrop_centre[1]
    a = dwx * dwx + dwz * dwz
    b = qx * dwx + qz * dwz
    c = qx * qx + qz * qz - scene.backdrop_radius**2
    t_cyl = (np.sqrt(b * b - a * c) - b) / a
    idx = np.flatnonzero(t_cyl < depth)
    tc = t_cyl[idx]
    arc = np.float32(scene.backdrop_radius) * np.arctan2(qx + tc * dwx[idx], qz + tc * dwz[idx])
    on = float(origin[1]) + tc * dwy[idx] >= _skyline_top(scene, arc)
    depth[idx] = np.where(on, tc, np.inf)
    surface[idx] = np.where(on, BACKDROP, SKY)
    face = np.full(n, -1, dtype=np.int8)
    for i, box in enumerate(scene.boxes):
        bounds = _box_bounds(scene, i, frame, origin, yaw)
        if bounds is None:
            continue
        idx = _candidates(bounds, u, v, grid)
        if idx.size == 0:
            continue
        ol, dl = _box_local_rays(scene, i, frame, origin, yaw, dcx[idx], dcy[idx])
        t_near, entry_face, hit = _slab_test(box.half_size, ol, dl)
        closer = hit & (t_near < depth[idx])
        sel = idx[closer]
        depth[sel] = t_near[closer]
        surface[sel] = FIRST_BOX + i
        face[sel] = entry_face[closer]
    return Hits(depth=depth, surface=surface, face=face)


def _shade_boxes(
    scene: DriveScene,
    frame: int,
    origin: np.ndarray,
    yaw: float,
    hits: Hits,
    dcx: np.ndarray,
    dcy: np.ndarray,
    footprint_shift: float,
    colour: np.ndarray,
) -> None:
    """Texture box pixels in place; the texture lives in the box's object frame (moves with it)."""
    fx, fy, _, _ = _intrinsics(scene)
    order = np.argsort(hits.surface, kind="stable")
    bounds = np.searchsorted(hits.surface[order], np.arange(FIRST_BOX, FIRST_BOX + len(scene.boxes) + 1))
    for i, box in enumerate(scene.boxes):
        idx = order[bounds[i] : bounds[i + 1]]
        if idx.size == 0:
            continue
        ol, dl = _box_local_rays(scene, i, frame, origin, yaw, dcx[idx], dcy[idx])
        t = hits.depth[idx]
        face = hits.face[idx]
        axis = face // 2
        p = [ol[a] + t * dl[a] for a in range(3)]
        _, dl = _box_local_rays(scene, i, frame, origin, yaw, dcx[idx] - footprint_shift / t, dcy[idx])
        # Ray differentials (object frame): d dir/du = R(delta) (1/fx, 0, 0), d dir/dv = (0, 1/fy, 0);
        # on the plane with normal n: dp/du = t (ddu - d (n.ddu) / (n.d)), the same for v.
        delta = yaw - float(box.yaws[frame])
        ddu = (math.cos(delta) / fx, 0.0, -math.sin(delta) / fx)
        ddv = (0.0, 1.0 / fy, 0.0)
        d_normal = np.choose(axis, dl)
        ratio_u = np.choose(axis, [np.float32(x) for x in ddu]) / d_normal
        ratio_v = np.choose(axis, [np.float32(x) for x in ddv]) / d_normal
        sigma = [t * np.hypot(ddu[a] - dl[a] * ratio_u, ddv[a] - dl[a] * ratio_v) for a in range(3)]
        # Face coordinates: x faces use (z, y), y faces (x, z), z faces (x, y); each face its own offset.
        s_axis = np.where(axis == 0, 2, 0)
        t_axis = np.where(axis == 1, 2, 1)
        s = np.choose(s_axis, p) + face.astype(np.float32) * np.float32(53.0)
        rgb = shade(
            box.material,
            s=s,
            t=np.choose(t_axis, p),
            sigma_s=np.choose(s_axis, sigma),
            sigma_t=np.choose(t_axis, sigma),
            lattice=scene.lattice,
        )
        colour[idx] = rgb * box.face_shade[face][:, None]


def _shade_world(
    scene: DriveScene,
    origin: np.ndarray,
    yaw: float,
    hits: Hits,
    u: np.ndarray,
    v: np.ndarray,
    footprint_shift: float,
    colour: np.ndarray,
) -> None:
    """Texture road, backdrop and sky pixels in place (world-frame textures)."""
    fx, fy, _, _ = _intrinsics(scene)
    ox, oz = float(origin[0]), float(origin[2])
    idx = np.flatnonzero(hits.surface == GROUND)
    _, _, dwx, dwy, dwz = _world_dirs(scene, yaw, u[idx], v[idx])
    t = hits.depth[idx]
    fp_x, fp_y, fp_z = _footprint_dirs(yaw, dwx, dwy, dwz, t, footprint_shift)
    # Road plane (normal y): dp/du = t (cos, 0, -sin) / fx ; dp/dv = -t d / (fy d_y) in x and z.
    inv = np.float32(1.0 / fy) / fp_y
    sigma_x = t * np.hypot(np.float32(math.cos(yaw) / fx), fp_x * inv)
    sigma_z = t * np.hypot(np.float32(math.sin(yaw) / fx), fp_z * inv)
    # The road texture is stretched 4x along world z (streaks along the driving direction): seen at
    # grazing angles its image-space detail then stays comparable along u and v.
    stretch = np.float32(GROUND_STRETCH)
    colour[idx] = shade(
        scene.ground,
        s=ox + t * dwx,
        t=(oz + t * dwz) * stretch,
        sigma_s=sigma_x,
        sigma_t=sigma_z * stretch,
        lattice=scene.lattice,
    )
    idx = np.flatnonzero(hits.surface == BACKDROP)
    _, _, dwx, dwy, dwz = _world_dirs(scene, yaw, u[idx], v[idx])
    t = hits.depth[idx]
    radius = np.float32(scene.backdrop_radius)
    px = ox - scene.backdrop_centre[0] + t * dwx
    pz = oz - scene.backdrop_centre[1] + t * dwz
    fp_x, fp_y, fp_z = _footprint_dirs(yaw, dwx, dwy, dwz, t, footprint_shift)
    norm = np.sqrt(fp_x * fp_x + fp_y * fp_y + fp_z * fp_z)
    # Far and nearly uniform: an isotropic footprint, widened where the ray grazes the cylinder.
    cosine = np.maximum((px * fp_x + pz * fp_z) / (radius * norm), 0.3)
    sigma = t * norm / (np.float32(min(fx, fy)) * cosine)
    colour[idx] = shade(
        scene.backdrop,
        s=radius * np.arctan2(px, pz),
        t=float(origin[1]) + t * dwy,
        sigma_s=sigma,
        sigma_t=sigma,
        lattice=scene.lattice,
    )
    idx = np.flatnonzero(hits.surface == SKY)
    _, _, dwx, dwy, dwz = _world_dirs(scene, yaw, u[idx], v[idx])
    norm = np.sqrt(dwx * dwx + dwy * dwy + dwz * dwz)
    # Sky: a function of the world direction only (at infinity: no parallax), smooth, no GT.
    mix = np.clip(0.15 - 3.0 * dwy / norm, 0.0, 1.0)[:, None]
    clouds = value_noise(dwx / norm * 6.0 + 7.0, dwy / norm * 18.0 + 3.0, scene.lattice)[:, None]
    colour[idx] = scene.sky_horizon + (scene.sky_zenith - scene.sky_horizon) * mix + 0.08 * (clouds - 0.5)


def _footprint_dirs(yaw: float, dwx, dwy, dwz, t, shift: float):
    """World directions (3 x (N,)) towards the hits from the rig centre, ``shift`` m along camera x.

    Texture band limits use ray differentials seen from the middle of the stereo rig, not from each
    camera: a point then gets the same footprint, hence the same colour, in the left and right views.
    """
    c, s = np.float32(math.cos(yaw)), np.float32(math.sin(yaw))
    step = np.float32(shift) / t
    return dwx - c * step, dwy, dwz + s * step


def _shade(
    scene: DriveScene,
    frame: int,
    origin: np.ndarray,
    yaw: float,
    u: np.ndarray,
    v: np.ndarray,
    hits: Hits,
    footprint_shift: float,
) -> np.ndarray:
    """Colours (N, 3) float32 of the hits of rays through pixels (u, v) (N,)."""
    colour = np.empty((u.size, 3), dtype=np.float32)
    _shade_world(scene, origin, yaw, hits, u, v, footprint_shift, colour)
    dcx, dcy, _, _, _ = _world_dirs(scene, yaw, u, v)
    _shade_boxes(scene, frame, origin, yaw, hits, dcx, dcy, footprint_shift, colour)
    return colour


def _edge_pixels(hits: Hits, height: int, width: int) -> np.ndarray:
    """Flat indices of pixels next to a change of surface or box face (silhouettes and creases)."""
    key = (hits.surface.astype(np.int32) * 8 + hits.face).reshape(height, width)
    edge = np.zeros((height, width), dtype=bool)
    across = key[:, 1:] != key[:, :-1]
    edge[:, 1:] |= across
    edge[:, :-1] |= across
    down = key[1:] != key[:-1]
    edge[1:] |= down
    edge[:-1] |= down
    return np.flatnonzero(edge)


def render_image(scene: DriveScene, frame: int, *, right: bool) -> np.ndarray:
    """The left (image_02) or right (image_03) RGB image of ``frame``: uint8 (H, W, 3)."""
    origin, yaw = scene.camera_pose(frame, right=right)
    u, v = _pixel_grid(scene.height, scene.width)
    hits = cast_rays(scene, frame, origin=origin, yaw=yaw, u=u, v=v, grid=(scene.height, scene.width))
    shift = -0.5 * scene.baseline if right else 0.5 * scene.baseline  # camera -> rig centre, along x
    colour = _shade(scene, frame, origin, yaw, u, v, hits, shift)
    # Textures are band-limited, geometry edges are not: supersample the pixels along silhouettes and
    # creases (a few %), so edges are anti-aliased like a real camera's and survive subpixel warps.
    idx = _edge_pixels(hits, scene.height, scene.width)
    if idx.size:
        su = (u[idx][None, :] + SUBPIXEL_OFFSETS[:, :1]).ravel()
        sv = (v[idx][None, :] + SUBPIXEL_OFFSETS[:, 1:]).ravel()
        sub_hits = cast_rays(scene, frame, origin=origin, yaw=yaw, u=su, v=sv)
        sub = _shade(scene, frame, origin, yaw, su, sv, sub_hits, shift)
        colour[idx] = sub.reshape(len(SUBPIXEL_OFFSETS), idx.size, 3).mean(axis=0)
    image = np.clip(colour, 0.0, 1.0) * 255.0 + 0.5
    return image.astype(np.uint8).reshape(scene.height, scene.width, 3)


def _visible(
    scene: DriveScene, frame: int, *, right: bool, u: np.ndarray, v: np.ndarray, depth: np.ndarray
) -> np.ndarray:
    """True where the point at pixel (u, v) and depth Z of a camera at ``frame`` is the first hit."""
    origin, yaw = scene.camera_pose(frame, right=right)
    hits = cast_rays(scene, frame, origin=origin, yaw=yaw, u=u.astype(np.float32), v=v.astype(np.float32))
    return hits.depth >= depth * (1.0 - VISIBLE_TOLERANCE)


def scene_flow_ground_truth(scene: DriveScene, frame: int) -> SceneFlowGT:
    """Exact disparity/flow GT of the left view from ``frame`` to ``frame + 1`` (see module docstring).

    occ maps: every pixel with a surface within GT_DEPTH_MAX (and, for flow/disp_1, in front of the
    camera at t+1 and encodable). noc maps additionally need the point visible (exact ray test) and
    inside the image in the left view at t+1; disp_noc_0 / disp_noc_1 also need it visible and
    inside the right view at t / t+1.
    """
    if not 0 <= frame < scene.num_frames - 1:
        raise ValueError(f"GT needs frames {frame} and {frame + 1}; the drive has {scene.num_frames} frames")
    height, width = scene.height, scene.width
    fx, fy, cx, cy = _intrinsics(scene)
    u, v = _pixel_grid(height, width)
    origin, yaw = scene.camera_pose(frame, right=False)
    hits = cast_rays(scene, frame, origin=origin, yaw=yaw, u=u, v=v, grid=(height, width))
    z = hits.depth.astype(np.float64)
    surface = np.isfinite(z) & (z <= GT_DEPTH_MAX)
    z = np.where(surface, z, 1.0)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=1).astype(np.float64)
    points = origin + (z[:, None] * rays) @ yaw_matrix(yaw).T  # world points at t
    obj_map = np.zeros(u.size, dtype=np.uint8)
    for i, box in enumerate(scene.boxes):
        if box.instance == 0:
            continue
        sel = hits.surface == FIRST_BOX + i
        obj_map[sel] = box.instance
        # Rigid motion with the box: object coordinates are fixed, the box pose changes.
        local = (points[sel] - box.centres[frame]) @ yaw_matrix(float(box.yaws[frame]))
        points[sel] = box.centres[frame + 1] + local @ yaw_matrix(float(box.yaws[frame + 1])).T
    origin1, yaw1 = scene.camera_pose(frame + 1, right=False)
    cam1 = (points - origin1) @ yaw_matrix(yaw1)
    z1 = cam1[:, 2]
    front = z1 > 1.0
    z1 = np.where(front, z1, 1.0)
    u1 = fx * cam1[:, 0] / z1 + cx
    v1 = fy * cam1[:, 1] / z1 + cy
    flow = np.stack([u1 - u, v1 - v], axis=1)
    disp_0 = fx * scene.baseline / z
    disp_1 = fx * scene.baseline / z1
    forward = surface & front & (np.abs(flow).max(axis=1) < MAX_FLOW) & (disp_1 < MAX_DISP)
    inside = forward & (u1 >= 0) & (u1 <= width - 1) & (v1 >= 0) & (v1 <= height - 1)
    noc = np.zeros_like(inside)
    idx = np.flatnonzero(inside)
    noc[idx] = _visible(scene, frame + 1, right=False, u=u1[idx], v=v1[idx], depth=z1[idx])
    right0 = np.zeros_like(noc)
    idx = np.flatnonzero(noc & (u - disp_0 >= 0))
    right0[idx] = _visible(scene, frame, right=True, u=u[idx] - disp_0[idx], v=v[idx], depth=z[idx])
    right1 = np.zeros_like(noc)
    idx = np.flatnonzero(noc & (u1 - disp_1 >= 0))
    right1[idx] = _visible(scene, frame + 1, right=True, u=u1[idx] - disp_1[idx], v=v1[idx], depth=z1[idx])

    def hw(x: np.ndarray) -> np.ndarray:
        return x.reshape(height, width, *x.shape[1:])

    return SceneFlowGT(
        disp_0=hw(np.where(surface, disp_0, 0.0).astype(np.float32)),
        disp_1=hw(np.where(forward, disp_1, 0.0).astype(np.float32)),
        flow=hw(np.where(forward[:, None], flow, 0.0).astype(np.float32)),
        disp_occ_0=hw(surface & (disp_0 < MAX_DISP)),
        disp_occ_1=hw(forward),
        flow_occ=hw(forward),
        disp_noc_0=hw(right0 & (disp_0 < MAX_DISP)),
        disp_noc_1=hw(right1),
        flow_noc=hw(noc),
        obj_map=hw(obj_map),
        surface=hw(hits.surface),
    )
