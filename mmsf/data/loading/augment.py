"""The paper's augmentations of a stereo clip, on uint8 frames with OpenCV, intrinsics kept exact.

A decoded sample is a ``StereoClip``: T uint8 BGR frames ``(H0, W0, 3)`` per view exactly as cv2 decodes them
(never modified), the intrinsics ``(3, 3)`` float64 of the *current* view, and for KITTI 2015 samples
the ground-truth maps ``(C, Hg, Wg)`` with their own K. Every random draw is shared by all frames and
both views (paper supplementary, Table 4). Order, as released (augmentations.py and
datasets/kitti_raw_multiframe.py): dataset-level crop -> flip with left/right swap -> scale-crop-resize ->
photometric. Evaluation is resize only.

Lazy rendering. The geometric steps only compose ``to_source``, a 3x3 affine mapping a pixel of the
current view to a pixel of the source frame, and the photometric step only composes a per-channel
256-entry float32 table. ``render`` then makes each output image with ONE
``cv2.warpAffine(WARP_INVERSE_MAP, INTER_LINEAR, BORDER_REPLICATE)`` (a plain slice when the map is an
integer shift) and writes the RGB ``(3, H, W)`` float32 planes with ``cv2.LUT`` (table = photometric
and the /255 normalisation): one pass over the output pixels, straight into the caller's buffer.
Departures from the released float pipeline: the resampled image is rounded to uint8 (1/255) before
the photometric table is applied, and cv2's bilinear is fixed point (1/32 px positions, 15-bit
weights; measured dot-centroid error < 0.01 px). The photometric function itself is exact in float.

Intrinsics exactness. Pixel centres sit at integer coordinates (u in 0..W-1, as in ``geometry``).
With ``exact=True`` (default) every transform keeps a 3D point's projection where the resampled image
shows it: K_out = inv(to_source) @ K_source (times diag(-1, 1, 1) after a flip: the mirrored world).
A flip maps u -> W-1-u, so cx' = W-1-cx; resampling the window [x0, x0+w-1] to W' pixels
(``align_corners=True``) scales by (W'-1)/(w-1). The released code uses cx' = W-cx and the scale W'/w
instead (up to ~1 px and ~0.3 px off at the image border); ``exact=False`` reproduces it (the images
are the same, only K differs). GT maps are cropped like the images but never resized or flipped
(sparse GT cannot be interpolated); their K is the original K after the crop.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from mmsf.geometry import crop_intrinsics, flip_intrinsics, scale_intrinsics

NORMALISE = (torch.arange(256, dtype=torch.uint8) / 255.0).numpy()  # float32 x/255, as uint8 -> [0, 1]


def _affine(a: float, c: float, e: float, f: float) -> np.ndarray:
    """[[a, 0, c], [0, e, f], [0, 0, 1]]: the only maps these augmentations compose."""
    return np.array([[a, 0.0, c], [0.0, e, f], [0.0, 0.0, 1.0]])


@dataclass
class StereoClip:
    """One stereo clip (see the module docstring). ``hw``: size of the current view."""

    left: list[np.ndarray]  # T frames, uint8 BGR (H0, W0, 3), as decoded
    right: list[np.ndarray]
    k_left: np.ndarray  # (3, 3) float64, valid for the current view
    k_right: np.ndarray
    baseline: float
    gt: dict[str, torch.Tensor] | None = None  # name -> (C, Hg, Wg)
    k_gt: np.ndarray | None = None
    to_source: np.ndarray = field(default_factory=lambda: np.eye(3))  # current pixel -> source pixel
    hw: tuple[int, int] = (0, 0)  # (0, 0): the source size
    tables: np.ndarray | None = None  # (3, 256) float32 per RGB channel; None = x / 255

    def __post_init__(self) -> None:
        if len(self.left) != len(self.right) or not self.left:
            raise ValueError(f"a clip needs as many left as right frames (>= 1), got "
                             f"{len(self.left)} and {len(self.right)}")
        shapes = {f.shape for f in (*self.left, *self.right)}
        if len(shapes) != 1 or len(next(iter(shapes))) != 3 or next(iter(shapes))[2] != 3:
            raise ValueError(f"clip frames must share one (H, W, 3) shape, got {sorted(shapes)}")
        if self.hw == (0, 0):
            self.hw = tuple(int(s) for s in self.left[0].shape[:2])


def crop(clip: StereoClip, *, x0: int, y0: int, height: int, width: int) -> StereoClip:
    """Integer crop of images and GT alike (the dataset-level 370x1224 crop)."""
    h, w = clip.hw
    if height > h or width > w or x0 < 0 or y0 < 0 or x0 + width > w or y0 + height > h:
        raise ValueError(f"crop {height}x{width} at ({x0}, {y0}) does not fit a {h}x{w} image")
    gt = None if clip.gt is None else {k: v[..., y0:y0 + height, x0:x0 + width] for k, v in clip.gt.items()}
    k_gt = None if clip.k_gt is None else crop_intrinsics(clip.k_gt, x0, y0)
    return dataclasses.replace(clip, k_left=crop_intrinsics(clip.k_left, x0, y0),
                               k_right=crop_intrinsics(clip.k_right, x0, y0), gt=gt, k_gt=k_gt,
                               to_source=clip.to_source @ _affine(1.0, x0, 1.0, y0), hw=(height, width))


def flip(clip: StereoClip, *, exact: bool = True) -> StereoClip:
    """Mirror both views and swap them: the new left view is the mirrored old right view.

    A mirrored right camera is a left camera of the mirrored world, so the baseline stays positive.
    Only for samples without GT (KITTI 2015 samples are never flipped, as released).
    """
    if clip.gt is not None:
        raise ValueError("samples with ground truth are not flipped (as in the released fine-tuning)")
    w = clip.hw[1]
    # exact: u' = W-1-u; released convention: cx' = W - cx (released augmentations.py).
    axis_width = w - 1 if exact else w
    return dataclasses.replace(clip, left=clip.right, right=clip.left,
                               k_left=flip_intrinsics(clip.k_right, axis_width),
                               k_right=flip_intrinsics(clip.k_left, axis_width),
                               to_source=clip.to_source @ _affine(-1.0, w - 1.0, 1.0, 0.0))


def _resample_scale(dst: int, window: int, exact: bool) -> float:
    if exact:
        return (dst - 1) / (window - 1) if window > 1 else 1.0
    return dst / window  # released: sx = W' / w (released augmentations.py)


def _step(dst: int, window: int) -> float:
    """Source pixels per output pixel of the align_corners=True resampling."""
    return (window - 1) / (dst - 1) if dst > 1 else 0.0


def scale_crop_resize(clip: StereoClip, *, x0: float, y0: float, crop_hw: tuple[int, int],
                      out_hw: tuple[int, int], exact: bool = True) -> StereoClip:
    """Bilinearly resample the window of size ``crop_hw`` at sub-pixel corner (x0, y0) to ``out_hw``.

    Output pixel (u, v) samples the current view at (x0 + u (w-1)/(W'-1), y0 + v (h-1)/(H'-1)), the
    ``align_corners=True`` mapping of the released ``grid_sample``. GT (sparse, never interpolated) is
    cropped to the same window but not resized, as in the released fine-tuning: the window must then sit
    on whole pixels, so that the prediction upsampled to the GT size lands on the GT's pixel grid.
    """
    (h, w), (hc, wc), (ho, wo) = clip.hw, crop_hw, out_hw
    if x0 < 0 or y0 < 0 or x0 + wc - 1 > w - 1 + 1e-6 or y0 + hc - 1 > h - 1 + 1e-6:
        raise ValueError(f"window {hc}x{wc} at ({x0:.2f}, {y0:.2f}) leaves the {h}x{w} image")
    sx, sy = _resample_scale(wo, wc, exact), _resample_scale(ho, hc, exact)

    def adjust(k):
        return scale_intrinsics(crop_intrinsics(k, x0, y0), sx, sy)

    gt, k_gt = clip.gt, clip.k_gt
    if gt is not None:
        if x0 != int(x0) or y0 != int(y0):
            raise ValueError(f"a sample with GT needs a whole-pixel window, got corner ({x0}, {y0})")
        xi, yi = int(x0), int(y0)
        gt = {k: v[..., yi:yi + hc, xi:xi + wc] for k, v in gt.items()}
        k_gt = None if k_gt is None else crop_intrinsics(k_gt, xi, yi)
    return dataclasses.replace(clip, k_left=adjust(clip.k_left), k_right=adjust(clip.k_right),
                               gt=gt, k_gt=k_gt,
                               to_source=clip.to_source @ _affine(_step(wo, wc), x0, _step(ho, hc), y0),
                               hw=(int(ho), int(wo)))


def resize(clip: StereoClip, *, out_hw: tuple[int, int], exact: bool = True) -> StereoClip:
    """Resize only (validation / evaluation): bilinear, ``align_corners=True``."""
    h, w = clip.hw
    if (h, w) == tuple(out_hw):
        return clip
    return scale_crop_resize(clip, x0=0.0, y0=0.0, crop_hw=(h, w), out_hw=out_hw, exact=exact)


def photometric(clip: StereoClip, *, gamma: float, brightness: float, colour: torch.Tensor) -> StereoClip:
    """``clamp(img ** gamma * brightness * colour[c], 0, 1)`` on every frame of both views.

    Composed into the per-channel tables: the same float32 expression as the released float pipeline,
    evaluated at the 256 input levels (exact for uint8 inputs).
    """
    tables = np.broadcast_to(NORMALISE, (3, 256)) if clip.tables is None else clip.tables
    x = torch.from_numpy(np.ascontiguousarray(tables, dtype=np.float32))
    c = colour.to(torch.float32).view(3, 1)
    out = (x.clamp(min=0.0) ** gamma * (brightness * c)).clamp(0.0, 1.0)
    return dataclasses.replace(clip, tables=out.numpy())


@dataclass
class RenderedClip:
    """A rendered clip: left/right ``(T, 3, H, W)`` RGB, float32 in [0, 1] or uint8 levels still to be
    mapped through ``tables`` ``(3, 256)`` float32 (see ``render``); K ``(3, 3)`` float64."""

    left: torch.Tensor
    right: torch.Tensor
    k_left: torch.Tensor
    k_right: torch.Tensor
    baseline: float
    gt: dict[str, torch.Tensor] | None = None
    k_gt: torch.Tensor | None = None
    tables: torch.Tensor | None = None


def _integer_shift(m: np.ndarray) -> tuple[int, int] | None:
    """(x0, y0) when ``m`` is a pure integer translation (a crop: slicing, no resampling)."""
    if m[0, 0] == 1.0 and m[1, 1] == 1.0 and float(m[0, 2]).is_integer() and float(m[1, 2]).is_integer():
        return int(m[0, 2]), int(m[1, 2])
    return None


def render(clip: StereoClip, *, left: torch.Tensor | None = None, right: torch.Tensor | None = None,
           dtype: torch.dtype = torch.float32) -> RenderedClip:
    """Resample every frame into ``left`` / ``right`` ``(T, 3, H, W)`` of ``dtype`` (new if None).

    float32: the RGB planes are written through the per-channel tables (photometric and /255) in
    the same pass. uint8: the resampled RGB levels are written as they are and the tables travel
    with the clip (``RenderedClip.tables``), to be applied later on the device that trains
    (``mmsf.data.loading.batch.ClipBatch.normalised``): a quarter of the bytes to move, and the same
    float values in the end. The buffers may live in shared memory (the loader's worker batches).
    """
    (h, w), t = clip.hw, len(clip.left)
    tables = np.broadcast_to(NORMALISE, (3, 256)) if clip.tables is None else clip.tables
    luts = [np.ascontiguousarray(tables[c], dtype=np.float32).reshape(1, 256) for c in range(3)]
    if dtype not in (torch.float32, torch.uint8):
        raise ValueError(f"render writes float32 or uint8 frames, not {dtype}")
    outputs = []
    for frames, out in ((clip.left, left), (clip.right, right)):
        if out is None:
            out = torch.empty((t, 3, h, w), dtype=dtype)
        if tuple(out.shape) != (t, 3, h, w) or out.dtype != dtype or not out.is_contiguous():
            raise ValueError(f"render buffer must be contiguous {dtype} {(t, 3, h, w)}, got "
                             f"{out.dtype} {tuple(out.shape)}")
        planes_out = out.numpy()
        shift = _integer_shift(clip.to_source)
        for i, frame in enumerate(frames):
            if shift is not None:  # crop / identity: a view, no copy
                img = frame[shift[1]:shift[1] + h, shift[0]:shift[0] + w]
            else:
                img = cv2.warpAffine(frame, clip.to_source[:2], (w, h),
                                     flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderMode=cv2.BORDER_REPLICATE)
            if dtype == torch.uint8:  # BGR (H, W, 3) -> RGB planes, one pass, in place
                dst = [planes_out[i, c] for c in range(3)]
                cv2.mixChannels([img], dst, [0, 2, 1, 1, 2, 0])
                continue
            bgr = cv2.split(img)
            for c in range(3):  # RGB output channel c is BGR plane 2 - c
                dst = planes_out[i, c]
                res = cv2.LUT(bgr[2 - c], luts[c], dst=dst)
                if not np.shares_memory(res, dst):  # cv2 allocated instead of writing in place
                    dst[...] = res
        outputs.append(out)
    k_gt = None if clip.k_gt is None else torch.from_numpy(np.asarray(clip.k_gt, dtype=np.float64))
    out_tables = None if dtype == torch.float32 else torch.from_numpy(np.array(tables, dtype=np.float32))
    return RenderedClip(outputs[0], outputs[1], torch.from_numpy(np.asarray(clip.k_left, dtype=np.float64)),
                        torch.from_numpy(np.asarray(clip.k_right, dtype=np.float64)), clip.baseline,
                        clip.gt, k_gt, out_tables)


def _uniform(gen: torch.Generator, low: float, high: float, size: int = 1) -> torch.Tensor:
    return low + (high - low) * torch.rand(size, generator=gen, dtype=torch.float64)


def random_crop(clip: StereoClip, *, crop_hw: tuple[int, int], gen: torch.Generator) -> StereoClip:
    """Uniform integer offsets (the released dataset-level crop)."""
    h, w = clip.hw
    if crop_hw[0] > h or crop_hw[1] > w:
        raise ValueError(f"crop {crop_hw[0]}x{crop_hw[1]} is larger than the {h}x{w} image")
    y0 = int(torch.randint(0, h - crop_hw[0] + 1, (1,), generator=gen))
    x0 = int(torch.randint(0, w - crop_hw[1] + 1, (1,), generator=gen))
    return crop(clip, x0=x0, y0=y0, height=crop_hw[0], width=crop_hw[1])


def center_crop(clip: StereoClip, *, crop_hw: tuple[int, int]) -> StereoClip:
    h, w = clip.hw
    if crop_hw[0] > h or crop_hw[1] > w:
        raise ValueError(f"crop {crop_hw[0]}x{crop_hw[1]} is larger than the {h}x{w} image")
    return crop(clip, x0=(w - crop_hw[1]) // 2, y0=(h - crop_hw[0]) // 2, height=crop_hw[0],
                width=crop_hw[1])


def random_scale_crop_resize(clip: StereoClip, *, out_hw: tuple[int, int], scale_range: tuple[float, float],
                             max_translation: float, gen: torch.Generator, exact: bool = True) -> StereoClip:
    """s ~ U[scale_range]; window floor(s H) x floor(s W) centred at the image centre plus
    t ~ U[-1, 1] * min(1 - s, max_translation) * 0.5 * (W, H) (released augmentations.py,
    Augmentation_SceneFlow_MultiFrame); corners stay inside."""
    h, w = clip.hw
    s = float(_uniform(gen, *scale_range))
    hc, wc = max(2, math.floor(h * s)), max(2, math.floor(w * s))
    t = _uniform(gen, -1.0, 1.0, 2) * min(1.0 - s, max_translation) * 0.5
    x0 = (w - wc) / 2.0 + float(t[0]) * w
    y0 = (h - hc) / 2.0 + float(t[1]) * h
    # the released code resamples t until the window is inside; clamping gives the same support
    x0 = min(max(x0, 0.0), float(w - wc))
    y0 = min(max(y0, 0.0), float(h - hc))
    if clip.gt is not None:  # GT is cropped, not resampled: keep the window on whole pixels
        x0, y0 = float(round(x0)), float(round(y0))
    return scale_crop_resize(clip, x0=x0, y0=y0, crop_hw=(hc, wc), out_hw=out_hw, exact=exact)


def random_photometric(clip: StereoClip, *, gen: torch.Generator) -> StereoClip:
    """gamma ~ U[0.8, 1.2], brightness ~ U[0.5, 2], colour ~ U[0.8, 1.2]^3 (paper Table 4)."""
    gamma = float(_uniform(gen, 0.8, 1.2))
    brightness = float(_uniform(gen, 0.5, 2.0))
    colour = _uniform(gen, 0.8, 1.2, 3)
    return photometric(clip, gamma=gamma, brightness=brightness, colour=colour)
