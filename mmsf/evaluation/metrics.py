"""The KITTI 2015 scene flow metric, following the official devkit (``evaluate_scene_flow.cpp``).

Pure numpy functions, shared by ``mmsf kitti-eval`` (PNG folders of any method) and
``mmsf evaluate`` (a checkpoint's dense predictions), so there is one implementation of the rules:

* outlier: ``err > 3 px AND err / |gt| > 5 %``; the devkit forms ``err`` and ``err / |gt|`` in float32
  and compares with the double constants, so an exact 5 % tie (4 px on 80 px) is an outlier while an
  error of exactly 3 px never is. (Comparing a float32 array with 0.05 in numpy >= 2 would round the
  threshold to float32 and lose the tie, hence the explicit float64 casts.)
* D1 = disp_0 outliers, D2 = disp_1 outliers, Fl = flow outliers (end-point error, relative to the GT
  flow magnitude), SF = D1 or D2 or Fl, counted only where disp_0, disp_1 and flow GT are all valid.
* bg / fg by ``obj_map`` (0 = background); ``occ`` and ``noc`` GT folders.
* missing estimates are filled by the devkit background interpolation before scoring; ``*_result``
  counts only pixels whose estimate was originally valid; density = valid estimates / GT pixels
  (for SF the disp_0 estimate's validity decides, as in the devkit).
* a non-finite estimate (NaN, inf: a diverged network) is an outlier wherever GT is valid, never
  correct (comparisons with NaN are false, so the plain test would count it as a hit); the pixels are
  counted (``frame_counts(...)["non_finite"]``, the summary's ``non_finite_estimates``).
* counts are pooled over images (sum of outliers / sum of pixels), never a mean of per-image rates;
  an empty pixel set gives 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmsf.evaluation.interpolation import interpolate_disparity, interpolate_flow

ABS_THRESH = 3.0
REL_THRESH = 0.05
REGIONS = ("bg", "fg", "all")
COUNT_COLUMNS = ("errors", "pixels", "errors_result", "pixels_result")
METRICS = ("D1", "D2", "Fl", "SF")
GT_SPLITS = ("occ", "noc")


@dataclass(frozen=True)
class FrameGT:
    """All KITTI 2015 ground truth of one image. Disparities (H, W) px, flows (H, W, 2) [u, v] px,
    ``*_valid`` (H, W) bool, ``obj_map`` (H, W) int (0 = background)."""

    disp_occ_0: np.ndarray
    disp_occ_0_valid: np.ndarray
    disp_occ_1: np.ndarray
    disp_occ_1_valid: np.ndarray
    disp_noc_0: np.ndarray
    disp_noc_0_valid: np.ndarray
    disp_noc_1: np.ndarray
    disp_noc_1_valid: np.ndarray
    flow_occ: np.ndarray
    flow_occ_valid: np.ndarray
    flow_noc: np.ndarray
    flow_noc_valid: np.ndarray
    obj_map: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.disp_occ_0.shape)


@dataclass(frozen=True)
class FrameEstimate:
    """A method's estimate of one image, in frame-10 coordinates at GT resolution.

    disp_0, disp_1: (H, W) px; flow: (H, W, 2) [u, v] px; ``*_valid``: (H, W) bool (dense methods:
    all True). ``disp_1`` is the disparity at t+1 warped into frame 10, as the benchmark expects.
    A NaN or inf value is an outlier even where it is flagged invalid: the devkit's formats cannot
    hold one, so it only comes from a diverged network, and interpolating over it would score it.
    """

    disp_0: np.ndarray
    disp_0_valid: np.ndarray
    disp_1: np.ndarray
    disp_1_valid: np.ndarray
    flow: np.ndarray
    flow_valid: np.ndarray


def disparity_outliers(*, gt: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """Devkit disparity outlier test. gt, estimate: (H, W) px -> (H, W) bool (garbage where gt invalid)."""
    gt32 = gt.astype(np.float32)
    est32 = estimate.astype(np.float32)
    with np.errstate(invalid="ignore", over="ignore"):
        err = np.abs(gt32 - est32)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = err / np.abs(gt32)
    outliers = (err.astype(np.float64) > ABS_THRESH) & (rel.astype(np.float64) > REL_THRESH)
    return outliers | ~np.isfinite(est32)


def flow_outliers(*, gt: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """Devkit flow outlier test. gt, estimate: (H, W, 2) px -> (H, W) bool."""
    gt32 = gt.astype(np.float32)
    est32 = estimate.astype(np.float32)
    with np.errstate(invalid="ignore", over="ignore"):
        diff = gt32 - est32
        dist = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1])
    mag = np.sqrt(gt32[..., 0] * gt32[..., 0] + gt32[..., 1] * gt32[..., 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = dist / mag
    outliers = (dist.astype(np.float64) > ABS_THRESH) & (rel.astype(np.float64) > REL_THRESH)
    return outliers | ~np.isfinite(est32).all(axis=-1)


def region_counts(
    *, outliers: np.ndarray, gt_valid: np.ndarray, estimate_valid: np.ndarray, obj_map: np.ndarray
) -> np.ndarray:
    """Count outliers and pixels per region, in the devkit's order.

    Args: all (H, W); outliers/gt_valid/estimate_valid bool, obj_map int.
    Returns: (3, 4) int64, rows ``REGIONS`` (bg, fg, all), columns ``COUNT_COLUMNS``.
    """
    fg = obj_map != 0
    out = np.zeros((len(REGIONS), len(COUNT_COLUMNS)), dtype=np.int64)
    for row, region in enumerate((gt_valid & ~fg, gt_valid & fg, gt_valid)):
        result = region & estimate_valid
        out[row] = (
            np.count_nonzero(outliers & region),
            np.count_nonzero(region),
            np.count_nonzero(outliers & result),
            np.count_nonzero(result),
        )
    return out


def frame_counts(*, gt: FrameGT, estimate: FrameEstimate) -> dict[str, dict[str, np.ndarray]]:
    """Devkit counts of one image.

    Returns: ``{"occ"|"noc": {"D1"|"D2"|"Fl"|"SF": (3, 4) int64}}`` (see ``region_counts``), plus
    ``"non_finite": {"disp_0"|"disp_1"|"flow": int}``, the estimate's non-finite pixels (counted as
    outliers where GT is valid).
    """
    shape = gt.shape
    for name in ("disp_0", "disp_1", "flow"):
        if getattr(estimate, name).shape[:2] != shape:
            raise ValueError(
                f"estimate {name}: shape {getattr(estimate, name).shape[:2]} != GT shape {shape}"
            )
    disp_0 = interpolate_disparity(estimate.disp_0, estimate.disp_0_valid)
    disp_1 = interpolate_disparity(estimate.disp_1, estimate.disp_1_valid)
    flow, _ = interpolate_flow(estimate.flow, estimate.flow_valid)
    bad = _non_finite_masks(estimate)
    result: dict[str, dict] = {"non_finite": {name: int(np.count_nonzero(m)) for name, m in bad.items()}}
    for split in GT_SPLITS:
        d0_gt, d0_valid = getattr(gt, f"disp_{split}_0"), getattr(gt, f"disp_{split}_0_valid")
        d1_gt, d1_valid = getattr(gt, f"disp_{split}_1"), getattr(gt, f"disp_{split}_1_valid")
        fl_gt, fl_valid = getattr(gt, f"flow_{split}"), getattr(gt, f"flow_{split}_valid")
        d1_out = disparity_outliers(gt=d0_gt, estimate=disp_0) | bad["disp_0"]
        d2_out = disparity_outliers(gt=d1_gt, estimate=disp_1) | bad["disp_1"]
        fl_out = flow_outliers(gt=fl_gt, estimate=flow) | bad["flow"]
        sf_valid = d0_valid & d1_valid & fl_valid
        result[split] = {
            "D1": region_counts(
                outliers=d1_out, gt_valid=d0_valid, estimate_valid=estimate.disp_0_valid, obj_map=gt.obj_map
            ),
            "D2": region_counts(
                outliers=d2_out, gt_valid=d1_valid, estimate_valid=estimate.disp_1_valid, obj_map=gt.obj_map
            ),
            "Fl": region_counts(
                outliers=fl_out, gt_valid=fl_valid, estimate_valid=estimate.flow_valid, obj_map=gt.obj_map
            ),
            # devkit: SF's *_result and density use the disp_0 estimate's validity only
            "SF": region_counts(
                outliers=d1_out | d2_out | fl_out,
                gt_valid=sf_valid,
                estimate_valid=estimate.disp_0_valid,
                obj_map=gt.obj_map,
            ),
        }
    return result


def _non_finite_masks(estimate: FrameEstimate) -> dict[str, np.ndarray]:
    return {
        "disp_0": ~np.isfinite(estimate.disp_0),
        "disp_1": ~np.isfinite(estimate.disp_1),
        "flow": ~np.isfinite(estimate.flow).all(axis=-1),
    }


def _rate(errors: int, pixels: int) -> float:
    return 100.0 * float(errors) / float(max(pixels, 1))


class DevkitAccumulator:
    """Pools devkit counts over images and turns them into the benchmark's percentages."""

    def __init__(self) -> None:
        self.counts = {s: {m: np.zeros((3, 4), dtype=np.int64) for m in METRICS} for s in GT_SPLITS}
        self.num_images = 0
        self.non_finite = {"disp_0": 0, "disp_1": 0, "flow": 0}
        self.non_finite_images = 0

    def add(self, counts: dict[str, dict[str, np.ndarray]]) -> None:
        for split in GT_SPLITS:
            for metric in METRICS:
                self.counts[split][metric] += counts[split][metric]
        self.num_images += 1
        bad = counts.get("non_finite", {})
        for name in self.non_finite:
            self.non_finite[name] += int(bad.get(name, 0))
        self.non_finite_images += int(any(bad.values()))

    def summary(self) -> dict:
        """``{"occ"|"noc"|"occ_result"|"noc_result": {metric: {bg, fg, all}}, "density", "num_images",
        "density_per_metric", "counts"}``; rates and densities in percent."""
        out: dict = {}
        density: dict = {}
        for split in GT_SPLITS:
            out[split], out[f"{split}_result"], density[split] = {}, {}, {}
            for metric in METRICS:
                c = self.counts[split][metric]
                out[split][metric] = {r: _rate(c[i, 0], c[i, 1]) for i, r in enumerate(REGIONS)}
                out[f"{split}_result"][metric] = {r: _rate(c[i, 2], c[i, 3]) for i, r in enumerate(REGIONS)}
                density[split][metric] = _rate(c[2, 3], c[2, 1])
        out["density"] = density["occ"]["SF"]  # the leaderboard's density column (scene flow, all pixels)
        out["density_per_metric"] = density
        out["num_images"] = self.num_images
        # NaN / inf estimate pixels (each one scored as an outlier) and the images that had any
        out["non_finite_estimates"] = {**self.non_finite, "images": self.non_finite_images}
        out["counts"] = {
            s: {
                m: {
                    r: dict(zip(COUNT_COLUMNS, map(int, self.counts[s][m][i]))) for i, r in enumerate(REGIONS)
                }
                for m in METRICS
            }
            for s in GT_SPLITS
        }
        return out


def format_table(summary: dict) -> str:
    """A readable table of a ``DevkitAccumulator.summary()`` (percent)."""
    lines = [f"KITTI 2015 scene flow ({summary['num_images']} images, density {summary['density']:.2f} %)"]
    header = f"{'':14s}" + "".join(f"{m + '-' + r:>10s}" for m in METRICS for r in REGIONS)
    lines.append(header)
    for split in ("occ", "noc", "occ_result", "noc_result"):
        row = "".join(f"{summary[split][m][r]:10.2f}" for m in METRICS for r in REGIONS)
        lines.append(f"{split:14s}{row}")
    bad = summary.get("non_finite_estimates", {})
    if any(bad.get(name) for name in ("disp_0", "disp_1", "flow")):
        lines.append(f"WARNING: non-finite (NaN/inf) estimates in {bad['images']} of {summary['num_images']} "
                     f"images (disp_0 {bad['disp_0']}, disp_1 {bad['disp_1']}, flow {bad['flow']} pixels), "
                     "each scored as an outlier")
    return "\n".join(lines)


def flow_epe_sums(*, gt: np.ndarray, gt_valid: np.ndarray, estimate: np.ndarray) -> tuple[float, int]:
    """Sum of end-point errors over valid GT pixels and their count (pool, then divide).
    gt, estimate: (H, W, 2) px; gt_valid: (H, W) bool."""
    diff = gt.astype(np.float64) - estimate.astype(np.float64)
    epe = np.sqrt((diff**2).sum(axis=-1))
    return float(epe[gt_valid].sum()), int(np.count_nonzero(gt_valid))


def depth_error_sums(
    *, gt_disparity: np.ndarray, gt_valid: np.ndarray, pred_depth: np.ndarray, fx: float, baseline: float
) -> dict[str, float]:
    """Pooled depth error sums over valid GT disparity pixels (released eval: GT depth = fx*b/d_gt, no
    cap, no median scaling). Returns sums of abs_rel, sq_rel, squared error and the pixel count.
    gt_disparity, pred_depth: (H, W); gt_valid: (H, W) bool."""
    gt_depth = fx * baseline / gt_disparity[gt_valid].astype(np.float64)
    pred = pred_depth[gt_valid].astype(np.float64)
    diff = pred - gt_depth
    return {
        "abs_rel": float((np.abs(diff) / gt_depth).sum()),
        "sq_rel": float((diff**2 / gt_depth).sum()),
        "sq": float((diff**2).sum()),
        "count": int(np.count_nonzero(gt_valid)),
    }
