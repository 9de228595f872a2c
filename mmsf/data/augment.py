"""The paper's augmentations of a stereo clip, with the camera intrinsics kept exact.

One sample is a ``Clip``: left/right frames ``(T, 3, H, W)`` float32 in [0, 1], their intrinsics
``(3, 3)`` float64, and for KITTI 2015 samples the ground-truth maps ``(C, Hg, Wg)`` with their own K.
Every random draw is shared by all frames and both views (paper supplementary, Table 4). Order, as
released (facts §4.4): dataset-level crop -> flip with left/right swap -> scale-crop-resize ->
photometric. Evaluation is resize only.

Intrinsics exactness. Pixel centres sit at integer coordinates (u in 0..W-1, as in ``geometry``).
With ``exact=True`` (default) every transform keeps a 3D point's projection where the resampled image
shows it: a flip maps u -> W-1-u, so cx' = W-1-cx; a bilinear ``align_corners=True`` resample of the
window [x0, x0+w-1] to W' pixels scales by (W'-1)/(w-1). The released code uses cx' = W-cx and the
scale W'/w instead (up to ~1 px and ~0.3 px off at the image border); ``exact=False`` reproduces it.
GT maps are cropped like the images but never resized or flipped (sparse GT cannot be interpolated);
their K is the original K after the crop.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from mmsf.geometry import crop_intrinsics, flip_intrinsics, scale_intrinsics


@dataclass
class Clip:
    """One stereo clip. ``gt``: name -> ``(C, Hg, Wg)`` tensor (KITTI 2015 only), valid with ``k_gt``."""

    left: torch.Tensor
    right: torch.Tensor
    k_left: torch.Tensor
    k_right: torch.Tensor
    baseline: float
    gt: dict[str, torch.Tensor] | None = None
    k_gt: torch.Tensor | None = None

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.left.shape[-2]), int(self.left.shape[-1])


def crop(clip: Clip, *, x0: int, y0: int, height: int, width: int) -> Clip:
    """Integer crop of images and GT alike (the dataset-level 370x1224 crop)."""
    h, w = clip.hw
    if height > h or width > w or x0 < 0 or y0 < 0 or x0 + width > w or y0 + height > h:
        raise ValueError(f"crop {height}x{width} at ({x0}, {y0}) does not fit a {h}x{w} image")
    window = (slice(y0, y0 + height), slice(x0, x0 + width))
    gt = None if clip.gt is None else {k: v[..., window[0], window[1]] for k, v in clip.gt.items()}
    k_gt = None if clip.k_gt is None else crop_intrinsics(clip.k_gt, x0, y0)
    return Clip(clip.left[..., window[0], window[1]], clip.right[..., window[0], window[1]],
                crop_intrinsics(clip.k_left, x0, y0), crop_intrinsics(clip.k_right, x0, y0),
                clip.baseline, gt, k_gt)


def flip(clip: Clip, *, exact: bool = True) -> Clip:
    """Mirror both views and swap them: the new left view is the mirrored old right view.

    A mirrored right camera is a left camera of the mirrored world, so the baseline stays positive.
    Only for samples without GT (KITTI 2015 samples are never flipped, as released).
    """
    if clip.gt is not None:
        raise ValueError("samples with ground truth are not flipped (as in the released fine-tuning)")
    w = clip.hw[1]
    # exact: u' = W-1-u; released convention: cx' = W - cx (facts §1.10).
    axis_width = w - 1 if exact else w
    return Clip(torch.flip(clip.right, dims=[-1]), torch.flip(clip.left, dims=[-1]),
                flip_intrinsics(clip.k_right, axis_width), flip_intrinsics(clip.k_left, axis_width),
                clip.baseline)


def _resample_scale(dst: int, window: int, exact: bool) -> float:
    if exact:
        return (dst - 1) / (window - 1) if window > 1 else 1.0
    return dst / window  # released: sx = W' / w (facts §1.10)


def scale_crop_resize(clip: Clip, *, x0: float, y0: float, crop_hw: tuple[int, int],
                      out_hw: tuple[int, int], exact: bool = True) -> Clip:
    """Bilinearly resample the window of size ``crop_hw`` at sub-pixel corner (x0, y0) to ``out_hw``.

    Output pixel (u, v) samples the source at (x0 + u (w-1)/(W'-1), y0 + v (h-1)/(H'-1)), the
    ``align_corners=True`` mapping of the released ``grid_sample``. GT is left untouched.
    """
    (h, w), (hc, wc), (ho, wo) = clip.hw, crop_hw, out_hw
    if x0 < 0 or y0 < 0 or x0 + wc - 1 > w - 1 + 1e-6 or y0 + hc - 1 > h - 1 + 1e-6:
        raise ValueError(f"window {hc}x{wc} at ({x0:.2f}, {y0:.2f}) leaves the {h}x{w} image")
    dtype, device = clip.left.dtype, clip.left.device
    xs = x0 + torch.arange(wo, dtype=torch.float64) * ((wc - 1) / max(wo - 1, 1))
    ys = y0 + torch.arange(ho, dtype=torch.float64) * ((hc - 1) / max(ho - 1, 1))
    # normalised coordinates for align_corners=True: -1 at pixel 0, +1 at pixel W-1
    gx = (2.0 * xs / max(w - 1, 1) - 1.0).to(dtype)
    gy = (2.0 * ys / max(h - 1, 1) - 1.0).to(dtype)
    grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1).to(device)
    frames = torch.cat([clip.left, clip.right], dim=0)
    out = F.grid_sample(frames, grid.expand(frames.shape[0], -1, -1, -1), mode="bilinear",
                        padding_mode="border", align_corners=True)
    t = clip.left.shape[0]
    sx, sy = _resample_scale(wo, wc, exact), _resample_scale(ho, hc, exact)

    def adjust(k):
        return scale_intrinsics(crop_intrinsics(k, x0, y0), sx, sy)

    return Clip(out[:t], out[t:], adjust(clip.k_left), adjust(clip.k_right), clip.baseline, clip.gt,
                clip.k_gt)


def resize(clip: Clip, *, out_hw: tuple[int, int], exact: bool = True) -> Clip:
    """Resize only (validation / evaluation): bilinear, ``align_corners=True``."""
    h, w = clip.hw
    if (h, w) == tuple(out_hw):
        return clip
    t = clip.left.shape[0]
    out = F.interpolate(torch.cat([clip.left, clip.right], dim=0), size=tuple(out_hw), mode="bilinear",
                        align_corners=True)
    sx, sy = _resample_scale(out_hw[1], w, exact), _resample_scale(out_hw[0], h, exact)
    return Clip(out[:t], out[t:], scale_intrinsics(clip.k_left, sx, sy),
                scale_intrinsics(clip.k_right, sx, sy), clip.baseline, clip.gt, clip.k_gt)


def photometric(clip: Clip, *, gamma: float, brightness: float, colour: torch.Tensor) -> Clip:
    """``clamp(img ** gamma * brightness * colour[c], 0, 1)`` on every frame of both views."""
    c = colour.to(clip.left.dtype).view(1, 3, 1, 1)

    def apply(x):
        return (x.clamp(min=0.0) ** gamma * (brightness * c)).clamp(0.0, 1.0)

    return dataclasses.replace(clip, left=apply(clip.left), right=apply(clip.right))


def _uniform(gen: torch.Generator, low: float, high: float, size: int = 1) -> torch.Tensor:
    return low + (high - low) * torch.rand(size, generator=gen, dtype=torch.float64)


def random_crop(clip: Clip, *, crop_hw: tuple[int, int], gen: torch.Generator) -> Clip:
    """Uniform integer offsets (the released dataset-level crop)."""
    h, w = clip.hw
    if crop_hw[0] > h or crop_hw[1] > w:
        raise ValueError(f"crop {crop_hw[0]}x{crop_hw[1]} is larger than the {h}x{w} image")
    y0 = int(torch.randint(0, h - crop_hw[0] + 1, (1,), generator=gen))
    x0 = int(torch.randint(0, w - crop_hw[1] + 1, (1,), generator=gen))
    return crop(clip, x0=x0, y0=y0, height=crop_hw[0], width=crop_hw[1])


def center_crop(clip: Clip, *, crop_hw: tuple[int, int]) -> Clip:
    h, w = clip.hw
    if crop_hw[0] > h or crop_hw[1] > w:
        raise ValueError(f"crop {crop_hw[0]}x{crop_hw[1]} is larger than the {h}x{w} image")
    return crop(clip, x0=(w - crop_hw[1]) // 2, y0=(h - crop_hw[0]) // 2, height=crop_hw[0],
                width=crop_hw[1])


def random_scale_crop_resize(clip: Clip, *, out_hw: tuple[int, int], scale_range: tuple[float, float],
                             max_translation: float, gen: torch.Generator, exact: bool = True) -> Clip:
    """s ~ U[scale_range]; window floor(s H) x floor(s W) centred at the image centre plus
    t ~ U[-1, 1] * min(1 - s, max_translation) * 0.5 * (W, H) (facts §4.4); corners stay inside."""
    h, w = clip.hw
    s = float(_uniform(gen, *scale_range))
    hc, wc = max(2, math.floor(h * s)), max(2, math.floor(w * s))
    t = _uniform(gen, -1.0, 1.0, 2) * min(1.0 - s, max_translation) * 0.5
    x0 = (w - wc) / 2.0 + float(t[0]) * w
    y0 = (h - hc) / 2.0 + float(t[1]) * h
    # the released code resamples t until the window is inside; clamping gives the same support
    x0 = min(max(x0, 0.0), float(w - wc))
    y0 = min(max(y0, 0.0), float(h - hc))
    return scale_crop_resize(clip, x0=x0, y0=y0, crop_hw=(hc, wc), out_hw=out_hw, exact=exact)


def random_photometric(clip: Clip, *, gen: torch.Generator) -> Clip:
    """gamma ~ U[0.8, 1.2], brightness ~ U[0.5, 2], colour ~ U[0.8, 1.2]^3 (paper Table 4)."""
    gamma = float(_uniform(gen, 0.8, 1.2))
    brightness = float(_uniform(gen, 0.5, 2.0))
    colour = _uniform(gen, 0.8, 1.2, 3)
    return photometric(clip, gamma=gamma, brightness=brightness, colour=colour)
