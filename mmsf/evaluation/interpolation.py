"""The KITTI devkit's background interpolation of missing estimates (``interpolateBackground``).

The devkit scores every ground-truth pixel, also where a submission left the estimate out; it
first fills the holes with this deliberately crude rule (so that sparse methods are penalised):

1. Row by row, a run of invalid pixels with valid neighbours on both sides gets
   ``min(left neighbour, right neighbour)`` (a constant, not a linear ramp; for flow, u and v each
   take their own minimum); a run touching the left or right border copies the nearest valid value.
2. Column by column, the (now fully invalid) rows above the first valid row copy it, and the rows
   below the last valid row copy that one. Fully invalid rows *between* valid rows stay unfilled.
3. Unfilled disparities read as -1 px and unfilled flow as (0, 0), exactly like the devkit's
   in-memory images, so an empty prediction counts as an outlier wherever |gt + 1| > 3 (disparity)
   or |flow_gt| > 3 (flow).

These are vectorised numpy re-statements of the devkit loops (``io_disp.h``/``io_flow.h``);
``tests/test_eval_kitti_metric.py`` checks each case against hand-computed values.
"""

from __future__ import annotations

import numpy as np

INVALID_DISPARITY = -1.0  # the devkit's in-memory marker for a missing disparity


def _check_2d(name: str, array: np.ndarray, shape: tuple[int, ...] | None = None) -> None:
    if array.ndim != 2 or (shape is not None and array.shape != shape):
        expected = "(H, W)" if shape is None else str(shape)
        raise ValueError(f"{name}: expected shape {expected}, got {array.shape}")


def _row_fill(values: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 1 (per row) for channel-stacked values.

    Args:
        values: (C, H, W) float32 estimates (garbage where invalid).
        valid: (H, W) bool.

    Returns:
        (filled (C, H, W) float32, row_valid (H,) bool: rows that had at least one valid pixel).
    """
    _, height, width = values.shape
    if valid.all():  # dense estimate (the common case for CNNs): nothing to fill
        return values.astype(np.float32), np.ones(height, dtype=bool)
    cols = np.arange(width)[None, :]
    # index of the nearest valid pixel to the left (-1: none) and to the right (width: none)
    left = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    right = np.minimum.accumulate(np.where(valid, cols, width)[:, ::-1], axis=1)[:, ::-1]
    has_left = left >= 0
    has_right = right < width
    left_val = np.take_along_axis(values, np.clip(left, 0, width - 1)[None], axis=2)
    right_val = np.take_along_axis(values, np.clip(right, 0, width - 1)[None], axis=2)
    # interior run: min of both neighbours; border runs: the one neighbour that exists
    filled = np.where(has_left & has_right, np.minimum(left_val, right_val), 0.0)
    filled = np.where(has_left & ~has_right, left_val, filled)
    filled = np.where(~has_left & has_right, right_val, filled)
    filled = np.where(valid[None], values, filled).astype(np.float32)
    return filled, valid.any(axis=1)


def _column_fill(values: np.ndarray, row_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 2: copy the first valid row upwards and the last valid row downwards.

    Returns:
        (values (C, H, W) float32, filled (H,) bool: rows that now hold a value).
    """
    height = row_valid.shape[0]
    if not row_valid.any():
        return values, row_valid.copy()
    valid_rows = np.flatnonzero(row_valid)
    first, last = int(valid_rows[0]), int(valid_rows[-1])
    out = values.copy()
    out[:, :first] = values[:, first : first + 1]
    out[:, last + 1 :] = values[:, last : last + 1]
    filled = row_valid.copy()
    filled[:first] = True
    filled[last + 1 : height] = True
    return out, filled


def interpolate_disparity(disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Devkit background interpolation of a disparity estimate.

    Args:
        disparity: (H, W) estimate in px (any value where invalid).
        valid: (H, W) bool, True where the estimate exists.

    Returns:
        (H, W) float32: every pixel filled, except fully invalid interior rows (and everything when
        nothing is valid), which hold -1 (the devkit's "invalid", scored as an estimate of -1 px).
    """
    _check_2d("disparity", disparity)
    _check_2d("valid", valid, disparity.shape)
    valid = valid.astype(bool)
    filled, row_valid = _row_fill(disparity.astype(np.float32)[None], valid)
    filled, rows = _column_fill(filled, row_valid)
    return np.where(rows[:, None], filled[0], np.float32(INVALID_DISPARITY)).astype(np.float32)


def interpolate_flow(flow: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Devkit background interpolation of an optical flow estimate (u and v independently).

    Args:
        flow: (H, W, 2) estimate [u, v] in px (any value where invalid).
        valid: (H, W) bool.

    Returns:
        (flow (H, W, 2) float32 with unfilled pixels (0, 0), filled (H, W) bool).
    """
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow: expected shape (H, W, 2), got {flow.shape}")
    _check_2d("valid", valid, flow.shape[:2])
    valid = valid.astype(bool)
    filled, row_valid = _row_fill(np.moveaxis(flow.astype(np.float32), 2, 0), valid)
    filled, rows = _column_fill(filled, row_valid)
    mask = np.broadcast_to(rows[:, None], valid.shape)
    out = np.where(mask[None], filled, np.float32(0.0))
    return np.moveaxis(out, 0, 2).astype(np.float32), mask.copy()
