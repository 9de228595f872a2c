"""Synthetic WSVD-style stereo web videos: side-by-side stereo clips of the synthetic world, clean or
with one injected defect each, so that the curation stage (``mmsf curate-wsvd``) runs and is tested
without YouTube.

Frames come from the ray-casting renderer of ``mmsf.synth.render`` (a drive of the synthetic
world, square pixels: f = 0.9 W, principal point at the centre). A defect is applied to the rendered
views; each one targets exactly one filter of ``mmsf.data.wsvd.filters``:

==================  =================================================================  ================
defect              what is done                                                       filter
==================  =================================================================  ================
clean               nothing                                                            (kept)
vertical            right view shifted down by 3 px                                    vertical
distortion          barrel distortion of the right view only (a mismatched lens)       distortion
narrow_baseline     right view rendered with 2 % of the baseline                       narrow_baseline
swapped             left and right views exchanged                                     swapped
letterbox           black bars (top 8, bottom 4, left 6, right 2 px of a 96x64 view)  (kept, cropped)
blur                Gaussian blur, sigma 2                                             blur
overlay             burnt-in caption and logo (cv2.putText) in both views              overlay
low_resolution      views downscaled by 2                                              resolution
static_scene        the first frame repeated                                           static_scene
==================  =================================================================  ================

Outputs (either layout or both): ``videos/<id>.mp4`` side by side (left = left half, as WSVD), and the
frame folders of the released Multi-Mono-SF loader ``frames/data/<id>/<frame:06d>_l.jpg`` / ``_r.jpg``;
``clips.json`` (a clip manifest of ``mmsf curate-wsvd``, one clip = the whole video) and
``expected.json`` (defect -> the filter that must drop it). Video codec: ``mp4v`` in an .mp4 (what
this OpenCV build writes: its FFmpeg has no H.264 encoder), or ``mjpg`` in an .avi, or lossless
``ffv1`` in an .avi. Same arguments, same frames (the encoders themselves are deterministic here).

Calibration (``calibration``): ``fixed`` renders every video with f = 0.9 W and the world's 0.54 m
baseline. ``random`` gives each clean video its own camera, unknown to the curation and the training (it
is only written to expected.json and the ground truth): f log-uniform in [0.625, 1.875] W (400-1200 px
at 640 px, the width of a 360p web video) and baseline log-uniform in [0.15, 0.30] m, redrawn while
f/W x baseline < 0.2 m (at the synthetic street's 9-100 m depths a smaller product leaves less disparity
spread than the narrow-baseline filter's 1.5 % of the width, and a clean video must be kept). Defect
videos reuse their drive's clean views (and camera). ``ground_truth`` writes ``gt/<id>.npz`` for every
clean video (``write_ground_truth``): the true camera and, on every ``gt_step``-th frame (the curation's
frame sampling), depth and optical flow of the left view.
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from mmsf.synth.render import render_image, scene_flow_ground_truth
from mmsf.synth.scene import make_drive_scene
from mmsf.utils.io import atomic_path, atomic_write_bytes, atomic_write_json

DEFECTS = ("clean", "vertical", "distortion", "narrow_baseline", "swapped", "letterbox", "blur", "overlay",
           "low_resolution", "static_scene")
# defect -> the filter of mmsf.data.wsvd.filters that must drop it (None: the clip is kept)
EXPECTED_FILTER = {"clean": None, "vertical": "vertical", "distortion": "distortion",
                   "narrow_baseline": "narrow_baseline", "swapped": "swapped", "letterbox": None,
                   "blur": "blur", "overlay": "overlay", "low_resolution": "resolution",
                   "static_scene": "static_scene"}
CODECS = {"mp4v": ("mp4v", ".mp4"), "mjpg": ("MJPG", ".avi"), "ffv1": ("FFV1", ".avi")}
VERTICAL_SHIFT_PX = 3.0
BARREL_K = 0.3  # displacement k r^2 of the half-diagonal, r = 1 at the corners
NARROW_BASELINE_SCALE = 0.02
BLUR_SIGMA = 2.0
# letterbox / pillarbox bars as fractions of the view (8, 4, 6, 2 px of a 96x64 view)
LETTERBOX = {"top": 8 / 64, "bottom": 4 / 64, "left": 6 / 96, "right": 2 / 96}


def letterbox_bars(*, height: int, width: int) -> dict[str, int]:
    """The bars (px) the letterbox defect paints on a ``height`` x ``width`` view."""
    return {side: int(round(frac * (height if side in ("top", "bottom") else width)))
            for side, frac in LETTERBOX.items()}


FIXED_FOCAL_PER_WIDTH = 0.9
RANDOM_FOCAL_PER_WIDTH = (0.625, 1.875)  # 400-1200 px at 640 px
RANDOM_BASELINE_M = (0.15, 0.30)
MIN_FOCAL_BASELINE = 0.2  # f/W x baseline (m): below it a clean video would fail the narrow-baseline filter
GT_STEP = 4  # the curation's frame sampling (mmsf.data.wsvd.filters.CurationConfig.frame_sampling)


@dataclasses.dataclass(frozen=True)
class Camera:
    """A video's stereo camera: focal length as a fraction of the view width, baseline in metres."""

    focal_per_width: float = FIXED_FOCAL_PER_WIDTH
    baseline_m: float | None = None  # None: the synthetic world's (0.54 m)


def random_camera(seed: int, index: int) -> Camera:
    """The ``random`` calibration of clean video ``index`` (module docstring), deterministic in both."""
    rng = np.random.default_rng([seed, index, 15])
    while True:
        f = float(np.exp(rng.uniform(*np.log(RANDOM_FOCAL_PER_WIDTH))))
        b = float(np.exp(rng.uniform(*np.log(RANDOM_BASELINE_M))))
        if f * b >= MIN_FOCAL_BASELINE:
            return Camera(focal_per_width=f, baseline_m=b)


def drive_scene(*, seed: int, drive_index: int, frames: int, height: int, width: int,
                camera: Camera = Camera(), baseline_scale: float = 1.0):
    """The ``DriveScene`` of one video: the world's drive with the video's square-pixel camera."""
    scene = make_drive_scene(seed=seed, drive_index=drive_index, num_frames=frames, anchor_frames=(),
                             height=height, width=width)
    f = camera.focal_per_width * width  # square pixels, like a web video (KITTI's resized K is anisotropic)
    k = np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    baseline = scene.baseline if camera.baseline_m is None else camera.baseline_m
    return dataclasses.replace(scene, k=k, baseline=baseline * baseline_scale)


def render_views(*, seed: int, drive_index: int, frames: int, height: int, width: int,
                 baseline_scale: float = 1.0, right_only: bool = False, camera: Camera = Camera()
                 ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Left and right BGR views ``(H, W, 3)`` uint8 of one synthetic drive (right only: left = [])."""
    scene = drive_scene(seed=seed, drive_index=drive_index, frames=frames, height=height, width=width,
                        camera=camera, baseline_scale=baseline_scale)

    def view(right: bool) -> list[np.ndarray]:  # the renderer gives RGB; OpenCV's files want BGR
        return [render_image(scene, t, right=right)[..., ::-1].copy() for t in range(frames)]

    lefts = [] if right_only else view(False)
    return lefts, view(True)


def write_ground_truth(path: Path, scene, *, step: int = GT_STEP) -> dict:
    """``path`` (.npz) with the true camera and, on frames 0, step, 2 step, ... of ``scene``, the left
    view's depth and optical flow to the next sampled frame (exact, from the renderer's geometry).

    Arrays: ``k`` (3, 3) float64 at (H, W); ``baseline`` (m); ``step``; ``frames`` (N,) the sampled video
    frames; ``depth`` (N-1, H, W) float32 m of frames[:-1] and ``depth_valid`` (surfaces within 80 m, as
    KITTI's LiDAR range); ``flow`` (N-1, H, W, 2) float32 px from frames[j] to frames[j+1] and
    ``flow_valid`` (the point stays in front of the camera; leaving the image is allowed, as KITTI's
    occ maps). Returns a summary (camera, frames).
    """
    if step < 1:
        raise ValueError(f"{path}: the ground-truth frame step must be >= 1, got {step}")
    picked = list(range(0, scene.num_frames, step))
    if len(picked) < 2:
        raise ValueError(f"{path}: {scene.num_frames} frames hold fewer than two frames {step} apart")
    boxes = tuple(dataclasses.replace(b, centres=b.centres[::step], yaws=b.yaws[::step]) for b in scene.boxes)
    sub = dataclasses.replace(scene, camera_positions=scene.camera_positions[::step],
                              camera_yaws=scene.camera_yaws[::step], boxes=boxes)
    fx = float(scene.k[0, 0])
    depth, depth_valid, flow, flow_valid = [], [], [], []
    for j in range(len(picked) - 1):
        gt = scene_flow_ground_truth(sub, j)
        valid = gt.disp_occ_0 & (gt.disp_0 > 0)
        depth.append(np.where(valid, fx * scene.baseline / np.where(valid, gt.disp_0, 1.0), 0.0))
        depth_valid.append(valid)
        flow.append(gt.flow)
        flow_valid.append(gt.flow_occ)

    buf = io.BytesIO()
    np.savez_compressed(buf, k=np.asarray(scene.k, dtype=np.float64), baseline=np.float64(scene.baseline),
                        step=np.int64(step), frames=np.asarray(picked, dtype=np.int64),
                        depth=np.stack(depth).astype(np.float32), depth_valid=np.stack(depth_valid),
                        flow=np.stack(flow).astype(np.float32), flow_valid=np.stack(flow_valid))
    atomic_write_bytes(Path(path), buf.getvalue())
    return {"focal_px": fx, "baseline_m": float(scene.baseline), "step": step, "frames": len(picked)}


def _barrel(image: np.ndarray, k: float) -> np.ndarray:
    h, w = image.shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    xn, yn = (u - w / 2) / (w / 2), (v - h / 2) / (h / 2)
    scale = 1 + k * (xn**2 + yn**2) / 2  # sample farther out: content is pulled towards the centre
    map_x, map_y = xn * scale * (w / 2) + w / 2, yn * scale * (h / 2) + h / 2
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _overlay(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    out = image.copy()
    scale = h / 160
    for colour, thickness in (((0, 0, 0), 3), ((255, 255, 255), 1)):  # outlined, as subtitles
        cv2.putText(out, "3D SBS", (int(0.08 * w), int(0.9 * h)), cv2.FONT_HERSHEY_SIMPLEX, scale, colour,
                    thickness, cv2.LINE_AA)
        cv2.putText(out, "TV", (int(0.72 * w), int(0.2 * h)), cv2.FONT_HERSHEY_SIMPLEX, scale, colour,
                    thickness, cv2.LINE_AA)
    return out


def apply_defect(defect: str, lefts: list[np.ndarray], rights: list[np.ndarray]
                 ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The views with ``defect`` injected (narrow_baseline is rendered, see ``make_video``)."""
    if defect in ("clean", "narrow_baseline"):
        return lefts, rights
    if defect == "vertical":
        shift = np.float32([[1, 0, 0], [0, 1, VERTICAL_SHIFT_PX]])
        h, w = rights[0].shape[:2]
        return lefts, [cv2.warpAffine(r, shift, (w, h), borderMode=cv2.BORDER_REFLECT) for r in rights]
    if defect == "distortion":
        return lefts, [_barrel(r, BARREL_K) for r in rights]
    if defect == "swapped":
        return rights, lefts
    if defect == "letterbox":
        h, w = lefts[0].shape[:2]
        bars = letterbox_bars(height=h, width=w)

        def paint(image: np.ndarray) -> np.ndarray:
            out = image.copy()
            out[: bars["top"]], out[h - bars["bottom"]:] = 0, 0
            out[:, : bars["left"]], out[:, w - bars["right"]:] = 0, 0
            return out

        return [paint(i) for i in lefts], [paint(i) for i in rights]
    if defect == "blur":
        return ([cv2.GaussianBlur(i, (0, 0), BLUR_SIGMA) for i in lefts],
                [cv2.GaussianBlur(i, (0, 0), BLUR_SIGMA) for i in rights])
    if defect == "overlay":
        return [_overlay(i) for i in lefts], [_overlay(i) for i in rights]
    if defect == "low_resolution":
        h, w = lefts[0].shape[:2]
        return ([cv2.resize(i, (w // 2, h // 2), interpolation=cv2.INTER_AREA) for i in lefts],
                [cv2.resize(i, (w // 2, h // 2), interpolation=cv2.INTER_AREA) for i in rights])
    if defect == "static_scene":
        return [lefts[0]] * len(lefts), [rights[0]] * len(rights)
    raise ValueError(f"unknown defect {defect!r}; known: {', '.join(DEFECTS)}")


def write_sbs_video(path: Path, lefts: list[np.ndarray], rights: list[np.ndarray], *, fps: float = 10.0,
                    codec: str = "mp4v") -> None:
    """Side-by-side video (left half = left view), written atomically."""
    if codec not in CODECS:
        raise ValueError(f"unknown codec {codec!r}; known: {', '.join(CODECS)}")
    fourcc, suffix = CODECS[codec]
    h, w = lefts[0].shape[:2]
    with atomic_path(path, suffix=suffix) as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), fps, (2 * w, h))
        if not writer.isOpened():
            raise RuntimeError(f"{path}: this OpenCV build cannot write {codec} video")
        if codec == "mjpg":
            writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 95)
        for left, right in zip(lefts, rights):
            writer.write(np.ascontiguousarray(np.concatenate([left, right], axis=1)))
        writer.release()


def write_frame_folder(root: Path, video_id: str, lefts: list[np.ndarray], rights: list[np.ndarray], *,
                       quality: int = 95) -> None:
    """The released Multi-Mono-SF WSVD layout: ``root/data/<id>/<frame:06d>_l.jpg`` and ``_r.jpg``."""
    folder = Path(root) / "data" / video_id
    for t, (left, right) in enumerate(zip(lefts, rights)):
        for view, image in (("l", left), ("r", right)):
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
            if not ok:
                raise RuntimeError(f"{folder}: JPEG encoding failed")
            atomic_write_bytes(folder / f"{t:06d}_{view}.jpg", buf.tobytes())


def make_synthetic_wsvd(out: Path, *, seed: int = 0, frames: int = 28, height: int = 64, width: int = 96,
                        defects: tuple[str, ...] = DEFECTS, clean_videos: int = 2,
                        layout: str = "both", codec: str = "mp4v", progress: bool = True,
                        calibration: str = "fixed", ground_truth: bool = False,
                        gt_step: int = GT_STEP) -> dict:
    """Render one video per defect (``clean_videos`` clean ones) into ``out``; return expected.json."""
    if calibration not in ("fixed", "random"):
        raise ValueError(f"calibration must be fixed or random, got {calibration!r}")
    if layout not in ("videos", "frames", "both"):
        raise ValueError(f"layout must be videos, frames or both, got {layout!r}")
    unknown = sorted(set(defects) - set(DEFECTS))
    if unknown:
        raise ValueError(f"unknown defect(s) {unknown}; known: {', '.join(DEFECTS)}")
    if frames < 2 or height < 16 or width < 16:
        raise ValueError(f"need frames >= 2 and views >= 16x16, got {frames} frames of {width}x{height}")
    out = Path(out)
    plan = [(f"clean_{i}", "clean", i) for i in range(clean_videos if "clean" in defects else 0)]
    # Defect videos reuse the clean videos' drives (rendering dominates the cost; the filters judge
    # every clip on its own, so a shared drive proves nothing about another video).
    plan += [(d, d, j % max(1, clean_videos)) for j, d in enumerate(d for d in defects if d != "clean")]
    base: dict[int, tuple[list, list]] = {}
    expected, manifest = {}, []
    for video_id, defect, drive in tqdm(plan, desc="synth-wsvd", unit="video", disable=not progress):
        camera = random_camera(seed, drive) if calibration == "random" else Camera()
        if drive not in base:
            base[drive] = render_views(seed=seed, drive_index=drive, frames=frames, height=height,
                                       width=width, camera=camera)
        lefts, rights = base[drive]
        if defect == "narrow_baseline":
            _, rights = render_views(seed=seed, drive_index=drive, frames=frames, height=height, width=width,
                                     baseline_scale=NARROW_BASELINE_SCALE, right_only=True, camera=camera)
        if defect == "clean" and ground_truth:
            scene = drive_scene(seed=seed, drive_index=drive, frames=frames, height=height, width=width,
                                camera=camera)
            write_ground_truth(out / "gt" / f"{video_id}.npz", scene, step=gt_step)
        lefts, rights = apply_defect(defect, lefts, rights)
        if layout in ("videos", "both"):
            write_sbs_video(out / "videos" / f"{video_id}{CODECS[codec][1]}", lefts, rights, codec=codec)
        if layout in ("frames", "both"):
            write_frame_folder(out / "frames", video_id, lefts, rights)
        expected[video_id] = {"defect": defect, "filter": EXPECTED_FILTER[defect]}
        if calibration == "random":  # the true camera (the pipeline never shows it to curation or training)
            expected[video_id].update(focal_px=camera.focal_per_width * width,
                                      baseline_m=camera.baseline_m)
        manifest.append({"video_id": video_id, "clips": [{"frames": list(range(frames)), "label": 1}]})
    atomic_write_json(out / "clips.json", manifest)
    record = {"seed": seed, "frames": frames, "height": height, "width": width, "codec": codec,
              "layout": layout, "calibration": calibration, "videos": expected}
    if ground_truth:
        record["ground_truth"] = {"folder": "gt", "step": gt_step}
    if "letterbox" in defects:
        record["letterbox_bars"] = letterbox_bars(height=height, width=width)
    atomic_write_json(out / "expected.json", record)
    return record
