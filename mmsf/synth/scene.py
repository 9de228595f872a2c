"""The synthetic KITTI world, part 1: what a drive contains (camera path, boxes, backdrop, textures).

World frame of a drive = the left camera at frame 0, in the KITTI camera convention: x right, y down,
z forward. The road is the plane ``y = CAMERA_HEIGHT`` (1.65 m below the camera, as KITTI's rig);
the camera never pitches or rolls, it only yaws about +y. Every object is an oriented box standing
on the road; its pose per frame is tabulated (``Box.centres``, ``Box.yaws``), so any frame can be
rendered on its own and the 3D motion of every surface point is known exactly. A vertical cylinder
60 m or more away from every camera position forms the backdrop, with a noisy skyline; above it is
sky (no surface, hence no ground truth, like KITTI).

Textures are procedural functions of surface coordinates in the object's own frame (metres), so a
surface point keeps its colour over time and across views. They are multi-octave value noise plus
box-filtered stripes/checkers (real edges, ~2 px wide), band-limited per pixel from its footprint
(ray differentials computed by the renderer) instead of supersampled: a noise octave has full weight
while its period spans >= 8 pixels and none below 4, so nothing aliases and bilinear warping (as in
the photometric losses) reproduces the texture closely. Silhouettes are not anti-aliased.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

CAMERA_HEIGHT = 1.65
BASELINE = 0.54
# Rectified colour camera of KITTI 2011_09_26 at 375x1242 (H, W); scaled to the chosen size.
KITTI_HW = (375, 1242)
KITTI_FX, KITTI_CX, KITTI_CY = 721.5377, 609.5593, 172.854
# A date no real KITTI recording has, so synthetic drives can never be mistaken for real ones.
SYNTH_DATE = "2000_01_01"
LATTICE_SIZE = 256  # value-noise lattice period (cells)
ROAD_HALF_WIDTH = 4.0  # static boxes keep this far (plus their half width) from the camera path
MIN_KITTI_FRAMES = 21  # a KITTI 2015 multiview sequence: frames 00..20
MAX_ANCHORS = 150  # moving boxes anchored in view at KITTI 2015 frames, per drive


@dataclass(frozen=True)
class SynthConfig:
    """What ``mmsf synth`` renders. ``drives`` counts all drives (train + val + excluded)."""

    seed: int = 0
    drives: int = 8
    frames: int = 40
    kitti2015: int = 40
    height: int = 375
    width: int = 1242
    png_compression: int = 3  # cv2 PNG level; fixed so the bytes are reproducible

    def __post_init__(self) -> None:
        if self.frames < 2:
            raise ValueError(f"SynthConfig.frames must be >= 2, got {self.frames}")
        if self.kitti2015 < 0 or self.kitti2015 > 999_999:
            raise ValueError(f"SynthConfig.kitti2015 must be in [0, 999999], got {self.kitti2015}")
        min_drives = 3 if self.kitti2015 > 0 else 2
        if self.drives < min_drives or self.drives > 9999:
            raise ValueError(
                f"SynthConfig.drives must be in [{min_drives}, 9999] (>= 1 train, >= 1 val"
                f"{', >= 1 excluded for KITTI 2015' if self.kitti2015 else ''}), got {self.drives}"
            )
        if self.height < 16 or self.width < 16:
            raise ValueError(f"SynthConfig image size must be >= 16x16, got {self.height}x{self.width}")
        if not 0 <= self.png_compression <= 9:
            raise ValueError(f"SynthConfig.png_compression must be in [0, 9], got {self.png_compression}")


def synth_intrinsics(*, height: int, width: int) -> np.ndarray:
    """KITTI's rectified intrinsics resized to (height, width): (3, 3) float64.

    Same convention as ``mmsf.geometry.resize_intrinsics`` (fx, cx scale with W; fy, cy with H), spelled
    out here so rendering does not import torch (a test checks the two agree).
    """
    sx, sy = width / KITTI_HW[1], height / KITTI_HW[0]
    return np.array(
        [[KITTI_FX * sx, 0.0, KITTI_CX * sx], [0.0, KITTI_FX * sy, KITTI_CY * sy], [0.0, 0.0, 1.0]]
    )


def yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation about +y (x right, y down, z forward): maps the forward axis to (sin, 0, cos)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass(frozen=True, eq=False)
class Material:
    """A procedural texture: colour = base + fBm * noise_colour + chroma * chroma_colour + pattern."""

    base: np.ndarray  # (3,) RGB in [0, 1]
    noise_colour: np.ndarray  # (3,) colour direction of the multi-octave luminance noise
    chroma_colour: np.ndarray  # (3,) colour direction of a low-frequency noise
    pattern_colour: np.ndarray  # (3,) added where the stripe/checker pattern is on
    frequency: float  # lowest noise octave, cycles per metre
    octaves: int
    gain: float  # amplitude ratio between successive octaves
    pattern: int  # 0 none, 1 checker, 2 stripes along s, 3 stripes along t
    period: float  # pattern period (m)
    offset: tuple[float, float]  # lattice offset, so materials sharing the lattice differ


@dataclass(frozen=True, eq=False)
class Box:
    """An oriented box standing on the road. Object axes: x width, y height (down), z length."""

    half_size: np.ndarray  # (3,) half extents (m)
    centres: np.ndarray  # (F, 3) world centre per frame
    yaws: np.ndarray  # (F,) heading per frame (rad)
    instance: int  # obj_map id: > 0 for moving boxes, 0 for static ones
    material: Material
    face_shade: np.ndarray  # (6,) brightness of faces -x,+x,-y,+y,-z,+z, baked in object space


@dataclass(frozen=True, eq=False)
class DriveScene:
    """Everything needed to render any frame of one drive (left or right view) and its ground truth."""

    k: np.ndarray  # (3, 3) left = right intrinsics
    height: int
    width: int
    baseline: float
    camera_positions: np.ndarray  # (F, 3) left camera centre per frame (world)
    camera_yaws: np.ndarray  # (F,)
    boxes: tuple[Box, ...]
    ground: Material
    backdrop: Material
    backdrop_centre: tuple[float, float]  # (x, z) of the backdrop cylinder axis
    backdrop_radius: float
    skyline: Material  # only its lattice offset/frequency: the 1D skyline height noise
    sky_horizon: np.ndarray  # (3,)
    sky_zenith: np.ndarray  # (3,)
    lattice: np.ndarray  # (LATTICE_SIZE**2,) float32 value-noise lattice in [0, 1]

    @property
    def num_frames(self) -> int:
        return len(self.camera_yaws)

    def camera_pose(self, frame: int, *, right: bool) -> tuple[np.ndarray, float]:
        """(origin (3,), yaw) of the left or right camera at ``frame``; the right one sits +baseline in x."""
        yaw = float(self.camera_yaws[frame])
        origin = self.camera_positions[frame].copy()
        if right:
            origin = origin + yaw_matrix(yaw) @ np.array([self.baseline, 0.0, 0.0])
        return origin, yaw


# ---------------------------------------------------------------------------------------- textures
def value_noise(x: np.ndarray, y: np.ndarray, lattice: np.ndarray) -> np.ndarray:
    """Smooth 2D value noise in [0, 1] at lattice coordinates (x, y): float32 arrays of shape (N,)."""
    xf, yf = np.floor(x), np.floor(y)
    fx, fy = x - xf, y - yf
    sx = fx * fx * (3.0 - 2.0 * fx)
    sy = fy * fy * (3.0 - 2.0 * fy)
    mask = LATTICE_SIZE - 1
    xi = xf.astype(np.int32) & mask
    yi = yf.astype(np.int32) & mask
    x1 = (xi + 1) & mask
    row0, row1 = yi * LATTICE_SIZE, ((yi + 1) & mask) * LATTICE_SIZE
    a = lattice[row0 + xi]
    a += (lattice[row0 + x1] - a) * sx
    b = lattice[row1 + xi]
    b += (lattice[row1 + x1] - b) * sx
    return a + (b - a) * sy


def filtered_square(x: np.ndarray, *, period: float, width: np.ndarray) -> np.ndarray:
    """A 0/1 square wave of ``period`` box-filtered over ``width`` (the pixel footprint): (N,) in [0, 1].

    Exact integral of the wave over [x - w/2, x + w/2] divided by w, so edges are anti-aliased and a
    footprint wider than the period averages to 0.5.
    """
    w = np.maximum(width, np.float32(period * 1e-3))
    x = x - np.floor(x / period) * period  # reduce first: keeps the float32 difference below exact

    def integral(z: np.ndarray) -> np.ndarray:
        q = np.floor(z / period)
        return q * (period * 0.5) + np.maximum(z - q * period - period * 0.5, 0.0)

    return (integral(x + 0.5 * w) - integral(x - 0.5 * w)) / w


def shade(
    material: Material,
    *,
    s: np.ndarray,
    t: np.ndarray,
    sigma_s: np.ndarray,
    sigma_t: np.ndarray,
    lattice: np.ndarray,
) -> np.ndarray:
    """Colour (N, 3) float32 of ``material`` at surface coordinates (s, t) (m) with footprints sigma (m)."""
    sigma = np.maximum(sigma_s, sigma_t)
    s = s + np.float32(material.offset[0])
    t = t + np.float32(material.offset[1])
    lum = np.zeros_like(s)
    amplitude, frequency = 0.8, material.frequency
    active = np.arange(s.size)  # pixels where the current octave still has weight (shrinks)
    s_act, t_act, sigma_act = s, t, sigma
    for octave in range(material.octaves):
        # Band limit: full weight while a cycle spans >= 8 footprints, zero below 4: no aliasing, and
        # detail that bilinear warping (as in the losses and the GT tests) reproduces well.
        weight = np.clip(2.0 - 8.0 * frequency * sigma_act, 0.0, 1.0)
        keep = weight > 0.0
        count = np.count_nonzero(keep)
        if count == 0:
            break
        if count < 0.75 * keep.size:  # finer octaves only where they are resolved: cheaper
            active, weight = active[keep], weight[keep]
            s_act, t_act, sigma_act = s_act[keep], t_act[keep], sigma_act[keep]
        shift = np.float32(37.0 * octave)
        noise = value_noise(s_act * frequency + shift, t_act * frequency, lattice) - 0.5
        if active.size == s.size:
            lum += (amplitude * weight) * noise
        else:
            lum[active] += (amplitude * weight) * noise
        amplitude *= material.gain
        frequency *= 2.0
    chroma = value_noise(s * 0.11 + 91.0, t * 0.11 + 13.0, lattice) - 0.5
    colour = material.base[None, :] + lum[:, None] * material.noise_colour[None, :]
    colour += chroma[:, None] * material.chroma_colour[None, :]
    if material.pattern:
        p = material.period
        edge = np.float32(2.0)  # edges ~2 px wide, like a real lens: still edges, but warpable
        if material.pattern == 1:
            a = filtered_square(s, period=p, width=edge * sigma_s)
            b = filtered_square(t, period=p, width=edge * sigma_t)
            on = a + b - 2.0 * a * b
        elif material.pattern == 2:
            on = filtered_square(s, period=p, width=edge * sigma_s)
        else:
            on = filtered_square(t, period=p, width=edge * sigma_t)
        colour += (on - 0.5)[:, None] * material.pattern_colour[None, :]
    return colour.astype(np.float32, copy=False)


def random_material(rng: np.random.Generator, *, frequency: float, octaves: int) -> Material:
    """A random coloured, multi-scale material (float32 colours)."""
    base = rng.uniform(0.25, 0.7, size=3)
    noise_dir = rng.uniform(0.6, 1.0, size=3) * rng.uniform(0.5, 0.9)
    chroma_dir = rng.normal(0.0, 0.25, size=3)
    pattern_dir = rng.uniform(0.15, 0.35) * rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 1.0, size=3)
    return Material(
        base=base.astype(np.float32),
        noise_colour=noise_dir.astype(np.float32),
        chroma_colour=chroma_dir.astype(np.float32),
        pattern_colour=pattern_dir.astype(np.float32),
        frequency=float(frequency * rng.uniform(0.8, 1.25)),
        octaves=octaves,
        gain=float(rng.uniform(0.75, 0.9)),  # fairly flat spectrum: fine detail for census losses
        pattern=int(rng.integers(0, 4)),
        period=float(rng.uniform(0.6, 2.5)),
        offset=(float(rng.uniform(0, 4096)), float(rng.uniform(0, 4096))),
    )


# --------------------------------------------------------------------------------------- the drive
def _camera_path(rng: np.random.Generator, num_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions (F, 3) and yaws (F,): ~0.5-1.2 m/frame forward (10 Hz) with a gently varying yaw."""
    f = np.arange(num_frames, dtype=np.float64)
    wobble = np.sin(2 * np.pi * f / rng.uniform(30, 80) + rng.uniform(0, 6.3))
    speed = np.clip(rng.uniform(0.6, 1.05) * (1.0 + 0.15 * wobble), 0.5, 1.2)
    turn = np.sin(2 * np.pi * f / rng.uniform(20, 60) + rng.uniform(0, 6.3))
    yaw_rate = np.radians(rng.uniform(0.2, 1.2)) * turn
    yaws = np.concatenate([[0.0], np.cumsum(yaw_rate[:-1])])
    steps = speed[:, None] * np.stack([np.sin(yaws), np.zeros_like(yaws), np.cos(yaws)], axis=1)
    positions = np.concatenate([np.zeros((1, 3)), np.cumsum(steps[:-1], axis=0)])
    return positions, yaws


def _box_material_and_shade(rng: np.random.Generator) -> tuple[Material, np.ndarray]:
    material = random_material(rng, frequency=0.6, octaves=6)
    shade_ = rng.uniform(0.7, 1.0, size=6)
    shade_[2] = 1.05  # the top face (-y) is the brightest, as under an overcast sky
    return material, shade_.astype(np.float32)


def _clear(centres: np.ndarray, radius: float, others: list[tuple[np.ndarray, float]], margin: float) -> bool:
    """True when a box (centres (F,3), bounding radius) keeps ``margin`` from every other disc always."""
    for other_centres, other_radius in others:
        gap = np.hypot(*(centres[:, [0, 2]] - other_centres[:, [0, 2]]).T)
        if np.any(gap < radius + other_radius + margin):
            return False
    return True


def _static_boxes(
    rng: np.random.Generator,
    *,
    num_frames: int,
    extended_positions: np.ndarray,
    extended_yaws: np.ndarray,
    discs: list[tuple[np.ndarray, float]],
) -> list[Box]:
    """Boxes beside the path (outside the road corridor), 1.5-4 m in size, up to ~40 m ahead of the end.

    ``discs`` (keep-out discs: centres (F, 3), radius) is extended with every box placed.
    """
    step = np.linalg.norm(np.diff(extended_positions[:, [0, 2]], axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    boxes: list[Box] = []
    s = rng.uniform(-2.0, 3.0)
    while s < arc[-1]:
        i = min(int(np.searchsorted(arc, s)), len(arc) - 1)
        half = rng.uniform(0.75, 2.0, size=3)
        side = rng.choice([-1.0, 1.0])
        lateral = side * (ROAD_HALF_WIDTH + half[0] + rng.uniform(0.0, 8.0))
        heading = float(extended_yaws[i])
        centre = extended_positions[i] + yaw_matrix(heading) @ np.array([lateral, 0.0, 0.0])
        centre[1] = CAMERA_HEIGHT - half[1]
        centres = np.repeat(centre[None, :], num_frames, axis=0)
        radius = float(np.hypot(half[0], half[2]))
        if _clear(centres, radius, discs, 0.3):
            material, face_shade = _box_material_and_shade(rng)
            yaw = heading + np.radians(rng.uniform(-15, 15))
            boxes.append(Box(half, centres, np.full(num_frames, yaw), 0, material, face_shade))
            discs.append((centres, radius))
        s += rng.uniform(2.0, 6.0)
    return boxes


def _moving_box(
    rng: np.random.Generator, anchor: int, positions: np.ndarray, yaws: np.ndarray, num_frames: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A car-like box seen 8-30 m ahead at frame ``anchor``, 0.5-1.5 m/frame in some direction."""
    half = np.array([rng.uniform(0.75, 1.1), rng.uniform(0.75, 1.0), rng.uniform(1.5, 2.0)])
    bearing = float(yaws[anchor]) + np.radians(rng.uniform(-22, 22))
    distance = rng.uniform(8.0, 30.0)
    start = positions[anchor] + distance * np.array([math.sin(bearing), 0.0, math.cos(bearing)])
    kind = rng.choice(["along", "oncoming", "crossing"])
    turn = {"along": 0.0, "oncoming": math.pi, "crossing": rng.choice([-1.0, 1.0]) * math.pi / 2}[kind]
    heading0 = float(yaws[anchor]) + turn + np.radians(rng.uniform(-15, 15))
    speed = rng.uniform(0.5, 1.5)
    yaw_rate = np.radians(rng.uniform(-1.0, 1.0))
    rel = np.arange(num_frames, dtype=np.float64) - anchor
    headings = heading0 + yaw_rate * rel
    velocity = speed * np.stack([np.sin(headings), np.zeros(num_frames), np.cos(headings)], axis=1)
    # Integrate the velocity from the anchor both ways (forward Euler steps of one frame).
    centres = np.empty((num_frames, 3))
    centres[anchor] = start
    for f in range(anchor + 1, num_frames):
        centres[f] = centres[f - 1] + velocity[f - 1]
    for f in range(anchor - 1, -1, -1):
        centres[f] = centres[f + 1] - velocity[f]
    centres[:, 1] = CAMERA_HEIGHT - half[1]
    return half, centres, headings


def make_drive_scene(
    *, seed: int, drive_index: int, num_frames: int, anchor_frames: tuple[int, ...], height: int, width: int
) -> DriveScene:
    """The seeded scene of one drive. Moving boxes are anchored (seen ahead) at ``anchor_frames``."""
    rng = np.random.default_rng([seed, drive_index])
    ahead = 45  # frames of path extrapolated beyond the drive, to place boxes seen ahead at the end
    ext_positions, ext_yaws = _camera_path(rng, num_frames + ahead)
    positions, yaws = ext_positions[:num_frames], ext_yaws[:num_frames]
    # Keep-out discs around both cameras so no box ever touches or swallows a camera.
    right = positions + np.stack([np.cos(yaws), np.zeros_like(yaws), -np.sin(yaws)], axis=1) * BASELINE
    discs: list[tuple[np.ndarray, float]] = [(positions, 1.5), (right, 1.5)]
    boxes = _static_boxes(
        rng, num_frames=num_frames, extended_positions=ext_positions, extended_yaws=ext_yaws, discs=discs
    )
    anchors = list(anchor_frames)
    if len(anchors) > MAX_ANCHORS:  # obj_map ids are uint8: spread a bounded number of movers instead
        anchors = [anchors[i] for i in np.linspace(0, len(anchors) - 1, MAX_ANCHORS).round().astype(int)]
    anchors += [int(a) for a in rng.integers(0, num_frames, size=2 + num_frames // 15)]
    instance = 0
    for anchor in anchors:
        for _ in range(30):  # rejection sampling; a deterministic function of the rng stream
            half, centres, headings = _moving_box(rng, anchor, positions, yaws, num_frames)
            radius = float(np.hypot(half[0], half[2]))
            if _clear(centres, radius, discs, 0.5):
                instance += 1
                material, face_shade = _box_material_and_shade(rng)
                boxes.append(Box(half, centres, headings, instance, material, face_shade))
                discs.append((centres, radius))
                break
    if instance > 255:
        raise ValueError(f"drive {drive_index}: {instance} moving boxes exceed the uint8 obj_map ids")
    centre_xz = positions[:, [0, 2]].mean(axis=0)
    reach = float(np.max(np.hypot(*(positions[:, [0, 2]] - centre_xz).T)))
    ground = dataclasses.replace(random_material(rng, frequency=0.3, octaves=7), pattern=1, period=2.5)
    ground = dataclasses.replace(ground, base=(ground.base * 0.5 + 0.2).astype(np.float32))
    backdrop = random_material(rng, frequency=0.08, octaves=6)
    backdrop = dataclasses.replace(backdrop, pattern=2, period=float(rng.uniform(3.0, 8.0)))
    skyline = random_material(rng, frequency=1.0 / 15.0, octaves=1)
    lattice = rng.random(LATTICE_SIZE * LATTICE_SIZE, dtype=np.float32)
    return DriveScene(
        k=synth_intrinsics(height=height, width=width),
        height=height,
        width=width,
        baseline=BASELINE,
        camera_positions=positions,
        camera_yaws=yaws,
        boxes=tuple(boxes),
        ground=ground,
        backdrop=backdrop,
        backdrop_centre=(float(centre_xz[0]), float(centre_xz[1])),
        backdrop_radius=60.0 + reach + float(rng.uniform(0.0, 15.0)),
        skyline=skyline,
        sky_horizon=rng.uniform([0.75, 0.8, 0.85], [0.9, 0.92, 0.98]).astype(np.float32),
        sky_zenith=rng.uniform([0.3, 0.45, 0.7], [0.45, 0.6, 0.9]).astype(np.float32),
        lattice=lattice,
    )
