"""Quality filters of WSVD-style stereo web videos (Multi-Mono-SF supplementary, "Training dataset
preparation"): measurements on a few frames of a clip, each compared with a threshold of ``CurationConfig``.

Every measurement works on the views as ``(H, W, 3)`` uint8 BGR arrays (one side-by-side half each,
left = left half as in WSVD). The filters, in the order a clip is judged (the first failing one drops it,
so each defect is blamed on the filter that targets it; all are measured and reported):

=================  =========================================================================  ==========
filter             measurement                                                                drops if
=================  =========================================================================  ==========
resolution         width, height of a view after black-border cropping                        < min
static_scene       median mean |grey(t) - grey(t+1)| of consecutive sampled frames (0..255)   < min
overlay            fraction of pixels that are an edge in (nearly) every sampled frame and    > max
                   keep their colour, while the scene moves: burnt-in text/logos/subtitles
blur               median variance of the Laplacian of the grey left view                     < min
stereo_matches     SIFT/ORB matches (ratio test, RANSAC fundamental matrix) left <-> right    < min
vertical           median |y_l - y_r| of the inliers in the central region (px)               > max
distortion         90th pct of |dy - median dy| of the inliers near the borders (px)          > max
narrow_baseline    5..95 % spread of x_l - x_r of the inliers, as a fraction of the width     < min
swapped            median x_l - x_r < 0 (left/right views exchanged)                          < 0
=================  =========================================================================  ==========

Black borders (letterbox / pillarbox bars) are not a reason to drop: rows/columns that are dark in every
sampled frame of both views are cropped, the same box for both views and the whole clip.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

FILTER_ORDER = ("resolution", "static_scene", "overlay", "blur", "stereo_matches", "vertical",
                "distortion", "narrow_baseline", "swapped")
# how each filter's measurement is compared with its threshold (kept when it holds)
COMPARISON = {"resolution": ">=", "static_scene": ">=", "overlay": "<=", "blur": ">=",
              "stereo_matches": ">=", "vertical": "<=", "distortion": "<=", "narrow_baseline": ">=",
              "swapped": ">="}


@dataclass(frozen=True, kw_only=True)
class CurationConfig:
    """Thresholds and settings of ``mmsf curate-wsvd`` (YAML: any subset of these keys).

    Pixel thresholds are in pixels of the video's views; defaults are meant for web videos of 360p
    and more (configs/curation/wsvd_synthetic.yaml holds the ones for the tiny synthetic videos).
    """

    # sampling (released WSVD loader: every 4th frame of a clip, every 2nd 5-frame sequence)
    frame_sampling: int = 4
    sequence_sampling: int = 2
    clip_length: int = 5  # frames per training sequence; clips with fewer sampled frames are dropped
    analysis_frames: int = 8  # sampled frames of a clip (evenly spread) the filters look at
    # resolution of one view after cropping black borders
    min_width: int = 320
    min_height: int = 240
    # black borders: a row/column is a bar when its 98th-percentile grey value stays below this
    black_level: float = 20.0
    max_border_fraction: float = 0.4  # never crop more than this fraction of a side
    # static scene: median mean absolute grey change between consecutive sampled frames (0..255)
    min_frame_change: float = 2.0
    # overlays: pixels that are an edge in >= overlay_persistence of the sampled frames and whose grey
    # value varies less than overlay_max_std over them, as a fraction of the view's pixels
    overlay_persistence: float = 0.85
    overlay_max_std: float = 6.0
    max_overlay_fraction: float = 0.002
    # blur / poor quality: median variance of the Laplacian of the grey left view
    min_sharpness: float = 60.0
    # stereo matching
    features: Literal["sift", "orb"] = "sift"
    ratio_test: float = 0.75
    ransac_threshold: float = 2.0  # px, RANSAC of the fundamental matrix (only removes false matches)
    min_matches: int = 30  # inliers over all analysed frames
    # vertical disparity: median |dy| of central inliers (r < 0.5 of the half-diagonal), px
    max_vertical_disparity: float = 1.0
    # lens distortion / bad rectification: p90 |dy - median dy| of inliers with r > 0.6, px
    max_border_residual: float = 1.5
    # narrow baseline: p95 - p5 of the inliers' horizontal disparity, fraction of the view width
    min_disparity_range: float = 0.015
    # negative median disparity: drop (default: also what convergent 3D rigs with content in front of
    # the screen give, which a swap does not fix) or swap the views and keep the clip
    swapped_action: Literal["drop", "swap"] = "drop"
    # assumed camera (the released WSVD loader: f = 700 px, principal point at the image centre)
    focal_px: float = 700.0
    baseline_m: float = 0.54  # unknown for web videos; KITTI's, so the losses run unchanged
    # stored frames
    image_format: Literal["jpg", "png"] = "jpg"
    jpeg_quality: int = 95

    def __post_init__(self) -> None:
        for name in ("frame_sampling", "sequence_sampling", "analysis_frames", "min_width", "min_height",
                     "min_matches"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.clip_length < 2:
            raise ValueError(f"clip_length must be >= 2, got {self.clip_length}")
        if self.analysis_frames < 2:
            raise ValueError(f"analysis_frames must be >= 2 (change and overlays compare frames), "
                             f"got {self.analysis_frames}")
        if not 0 < self.ratio_test < 1 or not 0 < self.overlay_persistence <= 1:
            raise ValueError("ratio_test must lie in (0, 1) and overlay_persistence in (0, 1]")
        if not 0 <= self.max_border_fraction < 0.5:
            raise ValueError(f"max_border_fraction must lie in [0, 0.5), got {self.max_border_fraction}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must lie in 1..100, got {self.jpeg_quality}")
        if self.focal_px <= 0 or self.baseline_m <= 0:
            raise ValueError("focal_px and baseline_m must be > 0")


def grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


# ---------------------------------------------------------------------------------------- borders
def _bar_extent(profile: np.ndarray, *, limit: int) -> tuple[int, int]:
    """(leading, trailing) count of True entries of a boolean profile, each at most ``limit``."""
    lead = int(np.argmin(profile)) if not profile.all() else len(profile)
    trail = int(np.argmin(profile[::-1])) if not profile.all() else len(profile)
    return min(lead, limit), min(trail, limit)


def black_border_box(views: list[np.ndarray], *, black_level: float, max_fraction: float
                     ) -> tuple[int, int, int, int]:
    """Crop box ``(x0, y0, width, height)`` without the black bars of every view in ``views``.

    A row (column) is a bar when its 98th-percentile grey value is below ``black_level`` in *every*
    view, so a dark frame somewhere in the clip does not shrink the box, and bars are only peeled off
    from the image boundary inwards (a dark stripe inside the picture stays).
    """
    h, w = views[0].shape[:2]
    rows = np.ones(h, dtype=bool)
    cols = np.ones(w, dtype=bool)
    for view in views:
        g = grey(view)
        rows &= np.percentile(g, 98, axis=1) < black_level
        cols &= np.percentile(g, 98, axis=0) < black_level
    top, bottom = _bar_extent(rows, limit=int(h * max_fraction))
    left, right = _bar_extent(cols, limit=int(w * max_fraction))
    return left, top, w - left - right, h - top - bottom


# ------------------------------------------------------------------------------- single-view checks
def frame_change(greys: list[np.ndarray]) -> float:
    """Median over consecutive sampled frames of the mean absolute grey difference (0..255)."""
    diffs = [float(np.mean(np.abs(a.astype(np.float32) - b.astype(np.float32))))
             for a, b in zip(greys[:-1], greys[1:])]
    return float(np.median(diffs))


def sharpness(greys: list[np.ndarray]) -> float:
    """Median variance of the Laplacian (a blurred or heavily compressed view has few high frequencies)."""
    return float(np.median([cv2.Laplacian(g, cv2.CV_64F).var() for g in greys]))


def overlay_mask(greys: list[np.ndarray], *, persistence: float, max_std: float) -> np.ndarray:
    """Pixels that look like a static overlay: bool ``(H, W)``.

    Burnt-in text, logos, watermarks and subtitles sit at fixed pixels while the scene behind them
    moves: their edges (Canny) are present in nearly every sampled frame and their grey value barely
    changes. What it catches: opaque or high-contrast static text/logos of any font or language.
    What it cannot catch: text that moves (scrolling credits) or shows in fewer than ``persistence``
    of the sampled frames (brief captions), faint semi-transparent watermarks without edges, and any
    overlay in a static shot (the static-scene filter drops those first). It also flags static parts
    of the scene that move with the camera (a car's bonnet or dashboard), which is wanted here:
    they carry no stereo/motion signal either.
    """
    edges = np.mean([cv2.Canny(g, 50, 150) > 0 for g in greys], axis=0)
    stack = np.stack(greys).astype(np.float32)
    mask = (edges >= persistence) & (stack.std(axis=0) <= max_std)
    # Canny responds to the image boundary after a crop: ignore a 2-pixel frame.
    mask[:2], mask[-2:], mask[:, :2], mask[:, -2:] = False, False, False, False
    return mask


# ------------------------------------------------------------------------------------------ stereo
@dataclass(frozen=True)
class StereoMatches:
    """Inlier correspondences pooled over the analysed frames: (N,) arrays in pixels."""

    x_left: np.ndarray
    y_left: np.ndarray
    x_right: np.ndarray
    y_right: np.ndarray

    def __len__(self) -> int:
        return len(self.x_left)


def match_stereo(lefts: list[np.ndarray], rights: list[np.ndarray], *, features: str, ratio: float,
                 ransac_threshold: float) -> StereoMatches:
    """Features of each left/right pair matched with a ratio test, false matches removed by RANSAC of
    a fundamental matrix per frame (the threshold is loose on purpose: the vertical-disparity and
    distortion checks must see the very offsets a tight epipolar model would throw away)."""
    if features == "sift":
        detector, norm = cv2.SIFT_create(), cv2.NORM_L2
    else:
        detector, norm = cv2.ORB_create(nfeatures=2000, edgeThreshold=15, patchSize=15), cv2.NORM_HAMMING
    matcher = cv2.BFMatcher(norm)
    pooled: list[np.ndarray] = []
    for left, right in zip(lefts, rights):
        kl, dl = detector.detectAndCompute(grey(left), None)
        kr, dr = detector.detectAndCompute(grey(right), None)
        if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
            continue
        good = [m[0] for m in matcher.knnMatch(dl, dr, k=2)
                if len(m) == 2 and m[0].distance < ratio * m[1].distance]
        if len(good) < 8:
            continue
        pl = np.float32([kl[m.queryIdx].pt for m in good])
        pr = np.float32([kr[m.trainIdx].pt for m in good])
        _, inliers = cv2.findFundamentalMat(pl, pr, cv2.FM_RANSAC, ransac_threshold, 0.999)
        if inliers is None:
            continue
        keep = inliers.ravel().astype(bool)
        pooled.append(np.concatenate([pl[keep], pr[keep]], axis=1))
    points = np.concatenate(pooled) if pooled else np.zeros((0, 4), np.float32)
    return StereoMatches(*(points[:, i].astype(np.float64) for i in range(4)))


def stereo_measurements(matches: StereoMatches, *, width: int, height: int) -> dict[str, float]:
    """vertical (px), border residual (px), disparity range (fraction of width), median disparity (px).

    Radii are normalised so that r = 1 at the corners: r = |((x - cx) / (W/2), (y - cy) / (H/2))| / sqrt(2).
    """
    dy = matches.y_left - matches.y_right
    dx = matches.x_left - matches.x_right
    xn = (matches.x_left - width / 2) / (width / 2)
    yn = (matches.y_left - height / 2) / (height / 2)
    r = np.hypot(xn, yn) / np.sqrt(2)
    centre, outer = r < 0.5, r > 0.6
    central_dy = float(np.median(dy[centre])) if centre.any() else float(np.median(dy))
    vertical = float(np.median(np.abs(dy[centre]))) if centre.any() else float(np.median(np.abs(dy)))
    # A rectification offset moves every point alike; lens distortion (or a rotation) grows towards the
    # borders: the residual around the central offset, near the borders.
    border = float(np.percentile(np.abs(dy[outer] - central_dy), 90)) if outer.sum() >= 5 else 0.0
    spread = float(np.percentile(dx, 95) - np.percentile(dx, 5)) / width
    return {"vertical": vertical, "distortion": border, "narrow_baseline": spread,
            "swapped": float(np.median(dx))}
