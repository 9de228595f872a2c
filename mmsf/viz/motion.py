"""Pictures of the camera/object motion split: moving pixels tinted, regions outlined and labelled."""

from __future__ import annotations

import cv2
import numpy as np

OUTLINE = (255, 220, 0)  # RGB, yellow: visible on road, sky and the red tint alike
TINT = np.array([255, 40, 40], np.float32)  # RGB of the moving-pixel tint


def draw_motion(image: np.ndarray, labels: np.ndarray, captions: dict[int, str], *,
                moving: np.ndarray | None = None, tint: float = 0.35) -> np.ndarray:
    """``image`` (H, W, 3) uint8 RGB with the ``moving`` (H, W) bool pixels tinted, each region of
    ``labels`` (H, W) int (0 = none) outlined and its caption (e.g. "12.3 m/s") written above it."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"draw_motion: expected an (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
    if labels.shape != image.shape[:2]:
        raise ValueError(f"draw_motion: labels {labels.shape} do not match the image {image.shape[:2]}")
    out = image.astype(np.float32)
    if moving is not None:
        out[moving] = (1.0 - tint) * out[moving] + tint * TINT
    out = np.ascontiguousarray(out.round().astype(np.uint8))
    scale = max(0.3, image.shape[0] / 400.0)
    for label, caption in sorted(captions.items()):
        region = (labels == label).astype(np.uint8)
        if not region.any():
            continue
        contours, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, OUTLINE, 1)
        x, y, _, _ = cv2.boundingRect(region)
        cv2.putText(out, caption, (x, max(y - 2, int(10 * scale))), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    OUTLINE, 1, cv2.LINE_AA)
    return out
