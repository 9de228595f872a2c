"""The KITTI devkit's error colour scale as a picture (the legend of ``mmsf.viz.figures``' error maps).

The devkit's log colour map (``LC`` in ``devkit/cpp/io_disp.h`` / ``io_flow.h``, ``errorImage(...,
log_colors=true)``) bins the normalised error ``min(err / 3 px, 20 * err / |gt|)`` (1 = exactly at the
outlier threshold of 3 px and 5 %) into ten classes whose bounds double from 1/16 to 16; the same table
colours the maps in ``mmsf.viz.figures``. ``error_scale`` draws that table as a labelled strip.
"""

from __future__ import annotations

import cv2
import numpy as np

from mmsf.viz.figures import _LOG_COLORS

# class bounds as text: 1/16 ... 16 times the outlier threshold
BOUNDS = ("0", "1/16", "1/8", "1/4", "1/2", "1", "2", "4", "8", "16")


def error_scale(height: int, width: int) -> np.ndarray:
    """(height, width, 3) uint8 RGB: the ten colour classes left (tiny error) to right (>= 16x the outlier
    threshold), each labelled with its lower bound, and a caption line; black = no GT, half brightness =
    only in the occ GT."""
    if height < 8 or width < 20:
        raise ValueError(f"error_scale: {width}x{height} px is too small")
    img = np.full((height, width, 3), 255, np.uint8)
    bar_top, bar_bottom = int(height * 0.38), int(height * 0.72)
    edges = np.linspace(0, width, len(_LOG_COLORS) + 1).round().astype(int)
    scale = max(0.3, height / 160.0)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for i, row in enumerate(_LOG_COLORS):
        colour = tuple(int(c) for c in row[2:5])
        img[bar_top:bar_bottom, edges[i]:edges[i + 1]] = colour
        cv2.putText(img, BOUNDS[i], (edges[i] + 2, bar_bottom + int(16 * scale)), font, 0.45 * scale,
                    (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "error / outlier threshold (3 px, 5 %)", (4, int(bar_top * 0.7)), font, 0.45 * scale,
                (0, 0, 0), 1, cv2.LINE_AA)
    threshold = edges[5]  # the class that starts at 1: an outlier
    cv2.line(img, (threshold, bar_top - 4), (threshold, bar_bottom + 2), (0, 0, 0), 2)
    return img
