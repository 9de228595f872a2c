"""The overlapped ``mmsf infer`` pipeline: a reader thread decodes frames ahead, the calling thread runs the
network, and writer threads store the results (HDF5) and draw the pictures, so decoding, writing and
drawing run while the network works on the next frame. Memory stays flat: queues are bounded and every
result is written as soon as it exists.

Outputs in ``out``: ``predictions.h5`` (``mmsf.inference.predictions_h5``), with ``pictures`` the per-frame
panel ``pictures/NNNNNN.png``, with ``ply`` the point cloud ``pointclouds/NNNNNN.ply``, with ``video`` the
overlay video (``mmsf.viz.sequence``); ``NNNNNN`` is the frame's index in the input.
"""

from __future__ import annotations

import contextlib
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
from mmsf.inference import predictions_h5, sources
from mmsf.inference.predictors import make_predictor
from mmsf.viz import figures, ply, sequence
from mmsf.viz.sequence import VideoWriter
from mmsf.wild.camera import UP_TO_SCALE_NOTE, inference_camera, is_up_to_scale

log = logging.getLogger(__name__)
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


@dataclass
class InferResult:
    path: Path
    frames_in: int
    frames_out: int
    seconds: float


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
                 image_hw, baseline: float) -> None:
        self.h5_sink, self.pic_sink, self.k, self.k_orig = h5_sink, pic_sink, k, k_orig
        self.image_hw, self.baseline = image_hw, baseline
        self.non_finite = 0  # pixels whose disparity is NaN/inf (recorded in the file, warned about)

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
        self.h5_sink.put({**arrays, "frame_names": name, "frame_index": index})
        if self.pic_sink is not None:
            self.pic_sink.put((index, name, image, arrays, self.k_orig))


class _Pictures:
    """Panel PNGs, point clouds and video frames of each result (runs in a writer thread)."""

    def __init__(self, out: Path, options: InferOptions, *, fps: float) -> None:
        self.out, self.options, self.scales = out, options, None
        self.video = VideoWriter(options.video, fps=fps) if options.video else None

    def __call__(self, item) -> None:
        index, name, image, maps, k = item
        if self.scales is None:
            self.scales = sequence.ColourScales.from_frame(maps)
        if self.options.pictures:
            panel = sequence.frame_panel(image, maps, self.scales, name=name)
            figures.write_png(self.out / "pictures" / f"{index:06d}.png", panel)
        if self.video is not None:
            self.video.write(sequence.overlay_frame(image, maps, self.scales, name=name))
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
    writer = h5_sink = pic_sink = post = None
    pictures = _Pictures(out, options, fps=source.fps or 10.0)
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
                else:
                    k_orig = sources.resolve_intrinsics(intrinsics=intrinsics, calib=calib,
                                                        image_hw=image_hw)
                k_net = sources.network_intrinsics(k_orig, image_hw, hw)
                k_dev = torch.as_tensor(k_orig, dtype=torch.float32, device=device)[None]
                k_net_dev = torch.as_tensor(k_net, dtype=torch.float32, device=device)[None]
                predictor = make_predictor(options.mode, model, k_net_dev, width=hw[1],
                                           flip_pp=options.flip_pp, reset_every=options.reset_every)
                attrs = {**options.attrs, "intrinsics": k_orig, "intrinsics_network": np.asarray(k_net),
                         "baseline": baseline, "network_hw": list(hw), "image_hw": list(image_hw),
                         "mode": options.mode, "reset_every": options.reset_every,
                         "flip_postprocessing": options.flip_pp, "source": str(source.source),
                         "up_to_scale": up_to_scale}
                if up_to_scale:
                    attrs["scale_note"] = UP_TO_SCALE_NOTE
                writer = predictions_h5.PredictionWriter(out / "predictions.h5", attrs=attrs,
                                                         compression=options.compression)
                h5_sink = _Sink(writer.append, name="infer-h5")
                pic_sink = _Sink(pictures, name="infer-pictures")
                draw = options.pictures or options.video or options.ply
                post_fn = _Post(h5_sink, pic_sink if draw else None, k=k_dev, k_orig=k_orig,
                                image_hw=image_hw, baseline=baseline)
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
                       seconds=time.perf_counter() - start)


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
