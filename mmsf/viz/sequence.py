"""Pictures of a predicted sequence: the per-frame panel and the overlay video of ``mmsf infer``.

Colour scales are fixed for a whole sequence (taken from its first result), so colours mean the same in
every frame and the video does not flicker:

* panel (``frame_panel``): input | disparity (KITTI colour map) over optical flow (Middlebury wheel) |
  scene flow (CIE-LAB coding of ``mmsf.viz.colors``), each labelled;
* video frame (``overlay_frame``): the same 2x2 layout with optical flow and scene flow colours blended
  over the grey input, so moving objects can be found in the picture;
* with the motion split (``motion_tile``) the input tile shows the moving pixels tinted, each moving
  region outlined with its speed, and the camera's speed in its caption.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mmsf.viz import colors, figures
from mmsf.viz.motion import draw_motion

OVERLAY_ALPHA = 0.65  # weight of the colour code over the grey input in the video


@dataclass(frozen=True)
class ColourScales:
    """The top of each colour scale: disparity px, optical flow px, scene flow m."""

    max_disp: float
    max_flow: float
    max_sceneflow: float

    @classmethod
    def from_frame(cls, maps: dict[str, np.ndarray]) -> ColourScales:
        """Robust maxima (99th percentile, a little headroom) of one frame's maps."""
        def top(values: np.ndarray, floor: float) -> float:
            values = values[np.isfinite(values)]
            return max(floor, 1.1 * float(np.percentile(values, 99))) if values.size else floor

        return cls(
            max_disp=top(maps["disparity"], 1.0),
            max_flow=top(np.linalg.norm(maps["optical_flow"], axis=-1), 1.0),
            max_sceneflow=top(np.linalg.norm(maps["sceneflow"], axis=-1), 0.05),
        )


def colour_maps(maps: dict[str, np.ndarray], scales: ColourScales) -> list[np.ndarray]:
    """[disparity, optical flow, scene flow] colour pictures (RGB uint8)."""
    return [
        colors.disparity_to_color(maps["disparity"], max_disp=scales.max_disp),
        colors.flow_to_color(maps["optical_flow"], max_flow=scales.max_flow),
        colors.sceneflow_to_color(maps["sceneflow"], max_magnitude=scales.max_sceneflow),
    ]


def motion_tile(image: np.ndarray, step, *, up_to_scale: bool = False) -> tuple[np.ndarray, str]:
    """The input with the moving pixels tinted and each moving region outlined with its speed
    (``mmsf.viz.motion.draw_motion``), and its caption: the camera's speed, or why the step is
    unreliable. ``step`` a ``mmsf.inference.motion.FrameMotion``; speeds of an up-to-scale model are in
    its unit per second ("u/s"), not m/s."""
    unit = "u/s" if up_to_scale else "m/s"
    captions = {r.label: f"{r.speed:.1f} {unit}" for r in step.regions}
    tile = draw_motion(image, step.labels, captions, moving=step.camera.moving)
    cam = step.camera
    caption = (f"camera {cam.camera_speed(step.fps):.1f} {unit}, {len(step.regions)} moving"
               if cam.reliable else "camera motion unreliable: too little is static")
    if up_to_scale:
        caption += " (u: the model's unit, up to scale)"
    return tile, caption


def frame_panel(image: np.ndarray, maps: dict[str, np.ndarray], scales: ColourScales, *,
                name: str, first_tile: tuple[np.ndarray, str] | None = None) -> np.ndarray:
    """Input | disparity / optical flow | scene flow (LAB), ``(2H, 2W, 3)`` RGB uint8; ``first_tile``
    (picture, caption), e.g. ``motion_tile``, replaces the input."""
    disp, flow, sf = colour_maps(maps, scales)
    first, caption = first_tile if first_tile is not None else (image, "")
    labels = [f"{name} {caption}".strip(), f"disparity (0-{scales.max_disp:.0f} px)",
              f"optical flow (max {scales.max_flow:.0f} px)",
              f"scene flow, LAB (max {scales.max_sceneflow:.2f} m)"]
    return figures.grid([first, disp, flow, sf], labels=labels, columns=2)


def overlay_frame(image: np.ndarray, maps: dict[str, np.ndarray], scales: ColourScales, *,
                  name: str, first_tile: tuple[np.ndarray, str] | None = None) -> np.ndarray:
    """The video frame: input | disparity / flow and scene flow blended over the grey input;
    ``first_tile`` (picture, caption) replaces the input."""
    disp, flow, sf = colour_maps(maps, scales)
    grey = np.repeat(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=-1).astype(np.float32)

    def blend(colour: np.ndarray) -> np.ndarray:
        return np.clip(OVERLAY_ALPHA * colour + (1 - OVERLAY_ALPHA) * grey, 0, 255).astype(np.uint8)

    first, caption = first_tile if first_tile is not None else (image, "")
    labels = [f"{name} {caption}".strip(), "disparity", "optical flow over input",
              "scene flow (LAB) over input"]
    return figures.grid([first, disp, blend(flow), blend(sf)], labels=labels, columns=2)


class VideoWriter:
    """Frames (RGB uint8, one size) to a video with cv2, atomically: written under a temporary name and
    renamed in ``close()``. ``.mp4`` uses the MPEG-4 part 2 codec (mp4v), ``.avi`` Motion JPEG (MJPG):
    both are in every opencv-python build (H.264 is not)."""

    FOURCC = {".mp4": "mp4v", ".avi": "MJPG"}

    def __init__(self, path: str | os.PathLike, *, fps: float) -> None:
        self.path = Path(path)
        if self.path.suffix.lower() not in self.FOURCC:
            raise ValueError(f"{self.path}: video must end in .mp4 or .avi")
        self.fps = float(fps)
        self._writer = None
        self._size = None
        self.frames = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=self.path.suffix,
                                   dir=self.path.parent)
        os.close(fd)
        self.tmp_path = Path(tmp)

    def write(self, frame: np.ndarray) -> None:
        height, width = frame.shape[:2]
        if self._writer is None:
            fourcc = cv2.VideoWriter_fourcc(*self.FOURCC[self.path.suffix.lower()])
            # codecs want even sizes
            self._size = (width - width % 2, height - height % 2)
            self._writer = cv2.VideoWriter(str(self.tmp_path), fourcc, self.fps, self._size)
            if not self._writer.isOpened():
                raise RuntimeError(f"{self.path}: this OpenCV build cannot write {self.path.suffix} "
                                   f"({self.FOURCC[self.path.suffix.lower()]}) videos")
        bgr = cv2.cvtColor(np.ascontiguousarray(frame[: self._size[1], : self._size[0]]), cv2.COLOR_RGB2BGR)
        self._writer.write(bgr)
        self.frames += 1

    def close(self) -> Path:
        if self._writer is None:
            raise ValueError(f"{self.path}: no frames were written")
        self._writer.release()
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(self.tmp_path, 0o666 & ~mask)  # mkstemp made it 0600
        os.replace(self.tmp_path, self.path)
        return self.path

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.release()
        with contextlib.suppress(FileNotFoundError):
            self.tmp_path.unlink()
