"""Temporal consistency of scene flow (supplementary, "Temporal Consistency", Table 9).

The paper: "the average Euclidean distance of two corresponding scene flow vectors between the two
temporally consecutive estimates. The corresponding scene flow is found using the provided ground
truth labels ... assuming constant velocity." KITTI 2015 only gives ground truth for the pair
10 -> 11, and the paper gives no formula, so mmsf fixes this definition (docs/deviations.md, "Evaluation"):

* estimate A = forward scene flow of the triplet centred at frame 10 (frames 09, 10, 11):
  ``sf_10(p)``, the motion 10 -> 11 of the point seen at pixel p of frame 10;
* estimate B = forward scene flow of the previous triplet, centred at frame 09: ``sf_09``, the
  motion 09 -> 10, defined on the pixels of frame 09;
* correspondence from the GT flow of frame 10 under constant velocity: the point at pixel p of
  frame 10 was at ``q = p - F_gt(p)`` in frame 09 (the GT flow 10 -> 11 replayed backwards);
* TC = mean over all GT-valid pixels p (``flow_occ``) whose q lies inside the image of
  ``|| sf_10(p) - sf_09(q) ||_2`` (metres), ``sf_09(q)`` bilinearly interpolated, pooled over images.

Both estimates are taken at GT resolution (resized like the evaluation's scene flow).
"""

from __future__ import annotations

import numpy as np


def bilinear_sample(image: np.ndarray, *, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample ``image`` (H, W, C) at float pixel coordinates x, y (N,) -> (N, C); coordinates must lie
    in [0, W-1] x [0, H-1]."""
    height, width = image.shape[:2]
    x0 = np.clip(np.floor(x).astype(np.int64), 0, max(width - 2, 0))
    y0 = np.clip(np.floor(y).astype(np.int64), 0, max(height - 2, 0))
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def temporal_consistency_sums(
    *, sf_current: np.ndarray, sf_previous: np.ndarray, gt_flow: np.ndarray, gt_valid: np.ndarray
) -> tuple[float, int]:
    """Sum of ``|| sf_current(p) - sf_previous(p - gt_flow(p)) ||`` and the pixel count (see module doc).

    Args:
        sf_current: (H, W, 3) m, scene flow t -> t+1 on the pixels of frame t.
        sf_previous: (H, W, 3) m, scene flow t-1 -> t on the pixels of frame t-1.
        gt_flow: (H, W, 2) px, GT optical flow t -> t+1; gt_valid: (H, W) bool.
    """
    height, width = gt_valid.shape
    for name, arr, c in (
        ("sf_current", sf_current, 3),
        ("sf_previous", sf_previous, 3),
        ("gt_flow", gt_flow, 2),
    ):
        if arr.shape != (height, width, c):
            raise ValueError(f"{name}: expected shape {(height, width, c)}, got {arr.shape}")
    v, u = np.nonzero(gt_valid)
    qx = u - gt_flow[v, u, 0].astype(np.float64)
    qy = v - gt_flow[v, u, 1].astype(np.float64)
    inside = (qx >= 0) & (qx <= width - 1) & (qy >= 0) & (qy <= height - 1)
    if not inside.any():
        return 0.0, 0
    prev = bilinear_sample(sf_previous.astype(np.float64), x=qx[inside], y=qy[inside])
    curr = sf_current[v[inside], u[inside]].astype(np.float64)
    dist = np.linalg.norm(curr - prev, axis=-1)
    return float(dist.sum()), int(dist.size)
