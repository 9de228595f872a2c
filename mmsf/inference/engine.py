"""The overlapped ``mmsf infer`` pipeline: a reader thread decodes frames ahead, the calling thread runs the
network, and writer threads store the results (HDF5) and draw the pictures, so decoding, writing and
drawing run while the network works on the next frame. Memory stays flat: queues are bounded and every
result is written as soon as it exists.

Outputs in ``out``: ``predictions.h5`` (``mmsf.inference.predictions_h5``; with ``motion`` also the camera /
object motion split of every frame, ``mmsf.inference.motion``, in the maps ``moving``, ``motion_residual``,
``motion_labels`` and the tables ``motion`` and ``regions``), with ``pictures`` the per-frame
panel ``pictures/NNNNNN.png``, with ``ply`` the point cloud ``pointclouds/NNNNNN.ply``, with ``video`` the
overlay video (``mmsf.viz.sequence``); ``NNNNNN`` is the frame's index in the input.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from mmsf import geometry
from mmsf.inference import motion as motion_split
from mmsf.inference import predictions_h5, sources
from mmsf.inference.predictors import make_predictor
from mmsf.viz import figures, ply, sequence
from mmsf.viz.sequence import VideoWriter
from mmsf.wild.camera import UP_TO_SCALE_NOTE, inference_camera, is_up_to_scale

log = logging.getLogger(__name__)
MOTION_CONVENTION = ("motion/rotation R and motion/translation t map frame-t camera coordinates into frame "
                     "t+1's (static points: X + F = R X + t); motion/pose_change = [R^T | -R^T t] is camera "
                     "t+1's pose in camera t's coordinates; motion_residual = R^T (X + F - t) - X, the "
                     "object motion per frame in frame-t axes")
QUEUE_DEPTH = 4
_END = object()


class _Prefetch:
    """Iterate ``items`` in a thread, ``depth`` items ahead; its exceptions surface in the consumer."""

    def __init__(self, items: Iterable, *, depth: int = QUEUE_DEPTH, transform: Callable | None = None):
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(items, transform), daemon=True,
                                        name="infer-reader")
        self._thread.start()

    def _run(self, items, transform) -> None:
        try:
            for item in items:
                if self._stop.is_set():
                    return
                self._queue.put(transform(item) if transform else item)
            self._queue.put(_END)
        except BaseException as exc:  # handed to the consumer
            self._queue.put(exc)

    def __iter__(self):
        while True:
            item = self._queue.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def close(self) -> None:
        self._stop.set()
        while self._thread.is_alive():  # unblock a reader waiting on a full queue
            with contextlib.suppress(queue.Empty):
                self._queue.get(timeout=0.05)


class _Sink:
    """Run ``fn(item)`` for every ``put`` item in a thread; its first error is raised by ``put``/``close``."""

    def __init__(self, fn: Callable, *, name: str, depth: int = QUEUE_DEPTH) -> None:
        self._fn, self._error = fn, None
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._thread = threading.Thread(target=self._run, daemon=True, name=name)
        self._thread.start()

    def _run(self) -> None:
        while (item := self._queue.get()) is not _END:
            if self._error is None:
                try:
                    self._fn(item)
                except BaseException as exc:
                    self._error = exc

    def put(self, item) -> None:
        if self._error is not None:
            raise self._error
        self._queue.put(item)

    def close(self) -> None:
        self._queue.put(_END)
        self._thread.join()
        if self._error is not None:
            raise self._error


@dataclass
class InferOptions:
    mode: str = "stream"  # stream | window
    reset_every: int = 0  # stream: drop the recurrent states every N time steps (0: never)
    flip_pp: bool = True
    pictures: bool = False
    video: Path | None = None
    ply: bool = False
    ascii_ply: bool = False
    progress: bool = True
    attrs: dict = field(default_factory=dict)  # extra HDF5 attributes (checkpoint, preset, ...)
    compression: str | None = "gzip"  # predictions.h5: gzip | lzf | None
    motion: bool = True  # the camera / object motion split of every frame
    fps: float | None = None  # frame rate (Hz) for speeds and the video; None: the video's own, else 10


MOTION_UNITS_METRIC = "m, m/s (translations m per frame, speeds m/s at motion_fps)"
MOTION_UNITS_UP_TO_SCALE = ("the model's unit, not metres (up to scale): translations in units per frame, "
                            "speeds in units per second at motion_fps; rotations and masks are unit-free")


@dataclass
class InferResult:
    path: Path
    frames_in: int
    frames_out: int
    seconds: float
    motion_seconds: float = 0.0  # summed time of the motion analysis (in the post thread)


def motion_maps(step: motion_split.FrameMotion) -> dict[str, np.ndarray]:
    """The per-pixel motion maps of one frame for the HDF5 writer (names as in ``predictions.h5``)."""
    return {"moving": step.camera.moving, "motion_labels": step.labels,
            "motion_residual": np.ascontiguousarray(np.moveaxis(step.camera.residual, 0, -1))}


def motion_tables(step: motion_split.FrameMotion, row: int, region_start: int) -> dict[str, dict]:
    """The rows of one frame in the ``motion`` table (one row) and the ``regions`` table (one per
    region); ``row`` is the frame's row in the file, ``region_start`` the regions table's length."""
    cam, n, a = step.camera, len(step.regions), step.as_arrays()
    frame = {
        "rotation": cam.rotation[None], "translation": cam.translation[None],
        "pose_change": cam.pose_change[None], "camera_speed": np.array([cam.camera_speed(step.fps)]),
        "reliable": np.array([cam.reliable]), "reason": [cam.reason],
        "valid_pixels": np.array([cam.num_valid]), "static_pixels": np.array([cam.num_static]),
        "moving_pixels": np.array([int(cam.moving.sum())]),
        "region_start": np.array([region_start]), "region_count": np.array([n]),
    }
    regions = {
        "frame": np.full(n, row, np.int64), "label": np.arange(1, n + 1, dtype=np.int64),
        "pixels": a["region_pixels"], "bbox": a["region_bbox"],
        "centroid": np.array([r.centroid for r in step.regions], np.float64).reshape(n, 2),
        "mean_position": a["region_mean_position"], "mean_residual": a["region_mean_residual"],
        "speed": a["region_speed"],
    }
    return {"motion": frame, "regions": regions}


class _Store:
    """The HDF5 sink: a frame's maps, then its rows of the motion tables (one thread, in frame order)."""

    def __init__(self, writer: predictions_h5.PredictionWriter) -> None:
        self.writer, self.regions = writer, 0

    def __call__(self, item: dict) -> None:
        step = item.pop("_motion", None)
        row = self.writer.append(item)
        if step is not None:
            tables = motion_tables(step, row, self.regions)
            self.writer.append_rows("motion", tables["motion"])
            self.writer.append_rows("regions", tables["regions"])
            self.regions += len(step.regions)


def _result_maps(disp: torch.Tensor, sf: torch.Tensor, k: torch.Tensor, image_hw,
                 baseline: float) -> torch.Tensor:
    """Network-resolution disparity (fraction of width) and scene flow -> one (7, H, W) tensor at the
    image resolution: disparity px, depth m, scene flow m (3), optical flow px (2), like ``evaluate``."""
    disp_px = F.interpolate(disp, size=image_hw, mode="bilinear", align_corners=True) * image_hw[1]
    sf = F.interpolate(sf, size=image_hw, mode="bilinear", align_corners=True)
    depth = geometry.disp_to_depth(disp_px, k[:, 0, 0], baseline)
    flow = geometry.sceneflow_to_flow(sf, depth, k)
    return torch.cat([disp_px, depth, sf, flow], dim=1)[0]


def _split_maps(stack: np.ndarray) -> dict[str, np.ndarray]:
    depth = stack[1]
    return {
        "disparity": stack[0],
        "depth": depth,
        "sceneflow": np.ascontiguousarray(np.moveaxis(stack[2:5], 0, -1)),
        "optical_flow": np.ascontiguousarray(np.moveaxis(stack[5:7], 0, -1)),
        # depth pinned at the 80 m cap (sky, far away) carries no estimate
        "valid": np.isfinite(depth) & (depth < geometry.DEPTH_MAX),
    }


class _Post:
    """Results -> maps at the image resolution as numpy -> the HDF5 and picture sinks (a thread of its
    own: on a CPU the upsampling and geometry run beside the network's next time step)."""

    def __init__(self, h5_sink: _Sink, pic_sink: _Sink | None, *, k: torch.Tensor, k_orig: np.ndarray,
                 image_hw, baseline: float, motion_fps: float | None) -> None:
        self.h5_sink, self.pic_sink, self.k, self.k_orig = h5_sink, pic_sink, k, k_orig
        self.image_hw, self.baseline = image_hw, baseline
        self.non_finite = 0  # pixels whose disparity is NaN/inf (recorded in the file, warned about)
        self.motion_fps = motion_fps
        self.motion_seconds = 0.0

    def __call__(self, item) -> None:
        index, name, image, result = item
        if isinstance(result[1], torch.cuda.Event):
            host, ready = result
            ready.synchronize()
            stack = host.numpy()
        else:
            with torch.inference_mode():
                stack = _result_maps(*result, self.k, self.image_hw, self.baseline).numpy()
        arrays = _split_maps(stack)
        self.non_finite += int(arrays["disparity"].size - np.count_nonzero(np.isfinite(arrays["disparity"])))
        step = None
        row = {**arrays, "frame_names": name, "frame_index": index}
        if self.motion_fps is not None:
            start = time.perf_counter()
            # a frame where almost nothing is static comes back flagged (reliable False + reason), not raised
            step = motion_split.analyse_step(arrays["depth"], np.moveaxis(arrays["sceneflow"], -1, 0),
                                             self.k_orig, fps=self.motion_fps, valid=arrays["valid"])
            self.motion_seconds += time.perf_counter() - start
            row.update(motion_maps(step), _motion=step)
        self.h5_sink.put(row)
        if self.pic_sink is not None:
            self.pic_sink.put((index, name, image, arrays, self.k_orig, step))


class _Pictures:
    """Panel PNGs, point clouds and video frames of each result (runs in a writer thread)."""

    def __init__(self, out: Path, options: InferOptions, *, fps: float, up_to_scale: bool = False) -> None:
        self.out, self.options, self.scales, self.up_to_scale = out, options, None, up_to_scale
        self.video = VideoWriter(options.video, fps=fps) if options.video else None

    def __call__(self, item) -> None:
        index, name, image, maps, k, step = item
        if self.scales is None:
            self.scales = sequence.ColourScales.from_frame(maps)
        first = None
        if step is not None:
            first = sequence.motion_tile(image, step, up_to_scale=self.up_to_scale)
        if self.options.pictures:
            panel = sequence.frame_panel(image, maps, self.scales, name=name, first_tile=first)
            figures.write_png(self.out / "pictures" / f"{index:06d}.png", panel)
        if self.video is not None:
            self.video.write(sequence.overlay_frame(image, maps, self.scales, name=name, first_tile=first))
        if self.options.ply:
            points, cols = ply.depth_to_point_cloud(depth=maps["depth"], k=k, image=image,
                                                    max_depth=geometry.DEPTH_MAX * 0.999)
            ply.write_ply(self.out / "pointclouds" / f"{index:06d}.ply", points=points, colors=cols,
                          binary=not self.options.ascii_ply)

    def close(self, ok: bool) -> None:
        if self.video is None:
            return
        if ok and self.video.frames:
            self.video.close()
        else:
            self.video.abort()


def run_inference(model: torch.nn.Module, source: sources.FrameSource, out: Path, *, hw: tuple[int, int],
                  device: torch.device, intrinsics: str | None, calib: str | None,
                  options: InferOptions) -> InferResult:
    """Predict every frame of ``source`` that the mode gives a result (see ``mmsf.inference.predictors``)
    and write ``out/predictions.h5`` plus the optional pictures. Returns what was done."""
    out.mkdir(parents=True, exist_ok=True)
    baseline = float(getattr(model, "baseline", geometry.KITTI_BASELINE))
    up_to_scale = is_up_to_scale(model)
    pin = device.type == "cuda"
    reader = _Prefetch(source.frames, transform=lambda item: (*item, _to_tensor(item[1], pin)))
    writer = h5_sink = pic_sink = post = post_fn = None
    fps = motion_split.check_fps(options.fps or source.fps or motion_split.KITTI_FPS)
    pictures = _Pictures(out, options, fps=fps, up_to_scale=up_to_scale)
    progress = tqdm(desc=f"infer ({options.mode})", unit="frame", total=source.total,
                    disable=not options.progress)
    previous = None  # (index, name, image) of the last frame: the next result belongs to it
    frames_in = frames_out = 0
    start = time.perf_counter()
    ok = False
    try:
        for index, (name, image, tensor) in enumerate(reader):
            if writer is None:
                image_hw = tuple(image.shape[:2])
                if up_to_scale and not (intrinsics or calib):
                    # A model trained in the wild knows only its convention camera (mmsf.wild.camera).
                    k_orig = inference_camera(model, image_hw=image_hw)
                    k_source = "convention camera of the up-to-scale model"
                else:
                    k_orig = sources.resolve_intrinsics(intrinsics=intrinsics, calib=calib,
                                                        image_hw=image_hw)
                    k_source = ("--intrinsics" if intrinsics else "--calib" if calib
                                else "assumed: KITTI-like defaults (no --intrinsics / --calib)")
                    if options.motion and not (intrinsics or calib):
                        log.warning("the camera motion and object speeds use the assumed intrinsics too: "
                                    "give --intrinsics or --calib for metric camera motion")
                k_net = sources.network_intrinsics(k_orig, image_hw, hw)
                k_dev = torch.as_tensor(k_orig, dtype=torch.float32, device=device)[None]
                k_net_dev = torch.as_tensor(k_net, dtype=torch.float32, device=device)[None]
                predictor = make_predictor(options.mode, model, k_net_dev, width=hw[1],
                                           flip_pp=options.flip_pp, reset_every=options.reset_every)
                attrs = {**options.attrs, "intrinsics": k_orig, "intrinsics_network": np.asarray(k_net),
                         "baseline": baseline, "network_hw": list(hw), "image_hw": list(image_hw),
                         "mode": options.mode, "reset_every": options.reset_every,
                         "flip_postprocessing": options.flip_pp, "source": str(source.source),
                         "up_to_scale": up_to_scale, "intrinsics_source": k_source}
                if up_to_scale:
                    attrs["scale_note"] = UP_TO_SCALE_NOTE
                attrs["motion"] = options.motion
                if options.motion:
                    attrs.update({
                        "motion_fps": fps,
                        "motion_units": MOTION_UNITS_UP_TO_SCALE if up_to_scale else MOTION_UNITS_METRIC,
                        "motion_settings": json.dumps(dataclasses.asdict(motion_split.MotionSettings()),
                                                      sort_keys=True),
                        "motion_convention": MOTION_CONVENTION})
                writer = predictions_h5.PredictionWriter(out / "predictions.h5", attrs=attrs,
                                                         compression=options.compression)
                h5_sink = _Sink(_Store(writer), name="infer-h5")
                pic_sink = _Sink(pictures, name="infer-pictures")
                draw = options.pictures or options.video or options.ply
                post_fn = _Post(h5_sink, pic_sink if draw else None, k=k_dev, k_orig=k_orig,
                                image_hw=image_hw, baseline=baseline,
                                motion_fps=fps if options.motion else None)
                post = _Sink(post_fn, name="infer-post")
            frame = tensor.to(device, non_blocking=True).permute(2, 0, 1)[None].float().div_(255.0)
            frame = sources.resize_frame(frame, hw)
            with torch.inference_mode():
                result = predictor.push(frame)
                if result is not None and device.type == "cuda":
                    # upsampled on the GPU, copied to pinned memory without waiting: the post thread
                    # waits for the copy while this thread launches the next time step
                    stack = _result_maps(*result, k_dev, image_hw, baseline)
                    host = torch.empty(stack.shape, dtype=stack.dtype, pin_memory=True)
                    host.copy_(stack, non_blocking=True)
                    ready = torch.cuda.Event()
                    ready.record()
                    result = (host, ready)
            if result is not None:
                post.put((*previous, result))
                frames_out += 1
            previous = (index, name, image)
            frames_in += 1
            progress.update(1)
        for sink in (post, h5_sink, pic_sink):
            sink.close()
        _record_counts(writer, source, frames_in=frames_in, non_finite=post_fn.non_finite)
        ok = True
    finally:
        progress.close()
        reader.close()
        if not ok:
            for sink in (post, h5_sink, pic_sink):
                if sink is not None:
                    with contextlib.suppress(BaseException):  # the first error is the one raised
                        sink.close()
            if writer is not None:
                writer.abort()
        pictures.close(ok)
    path = writer.close()
    return InferResult(path=path, frames_in=frames_in, frames_out=frames_out,
                       seconds=time.perf_counter() - start,
                       motion_seconds=post_fn.motion_seconds if post_fn is not None else 0.0)


def _record_counts(writer, source: sources.FrameSource, *, frames_in: int, non_finite: int) -> None:
    """Store in the file's attributes what a user would otherwise not see: the frames read against the
    count the input announced (a video that ends early is warned about by ``sources``), and NaN/inf
    estimates (warned about here)."""
    if non_finite:
        log.warning("%s: %d pixel(s) with a non-finite (NaN/inf) disparity, stored as NaN and not valid",
                    writer.path, non_finite)
    writer.update_attrs({"frames_read": frames_in, "frames_expected": -1 if source.total is None
                         else source.total, "non_finite_pixels": non_finite})


def _to_tensor(image: np.ndarray, pin: bool) -> torch.Tensor:
    tensor = torch.from_numpy(image)
    return tensor.pin_memory() if pin else tensor
