"""KITTI 2015 scene flow submission format: write a method's results, read them back and score them.

Submission layout (the benchmark's zip root, also what ``mmsf kitti-eval --pred`` reads)::

    <pred>/disp_0/%06d_10.png   uint16, 1 channel, d * 256, >= 1 where valid, 0 = missing
    <pred>/disp_1/%06d_10.png   same; disparity at t+1 warped into frame 10 (frame-10 coordinates)
    <pred>/flow/%06d_10.png     uint16, 3 channels, RGB = (64 u + 2^15, 64 v + 2^15, valid)

Ground truth (``--gt``, a KITTI 2015 ``training`` folder)::

    <gt>/{disp_occ_0,disp_occ_1,disp_noc_0,disp_noc_1,flow_occ,flow_noc,obj_map}/%06d_10.png

Values are clipped before the uint16 cast (the released exporter cast first and wrapped negative or
overflowing values around; see ``mmsf.data.formats.kitti2015``'s encoders).

``--pred`` may also be the HDF5 file of ``mmsf evaluate --save-predictions``
(``mmsf.inference.predictions_h5`` layout: ``disparity``, ``disparity_next``, ``optical_flow`` ... per row,
``kitti_id`` per row): the full-precision float32 estimates are scored, without the PNGs' 1/256 px and
1/64 px quantisation; NaN (non-finite) values count as missing, like an invalid PNG pixel.
"""

from __future__ import annotations

import re
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from mmsf.data.formats import kitti2015
from mmsf.evaluation.metrics import DevkitAccumulator, FrameEstimate, FrameGT, frame_counts
from mmsf.inference.predictions_h5 import open_predictions

SUBMISSION_DIRS = ("disp_0", "disp_1", "flow")
_NAME = re.compile(r"^(\d{6})_10\.png$")


def resolve_gt_dir(gt_dir: str | Path) -> Path:
    """Accept a ``training`` folder or a folder holding ``training/`` (e.g. ``data_scene_flow``)."""
    gt_dir = Path(gt_dir)
    if not (gt_dir / "disp_occ_0").is_dir() and (gt_dir / "training" / "disp_occ_0").is_dir():
        gt_dir = gt_dir / "training"
    missing = [name for name in kitti2015.GT_NAMES if not (gt_dir / name).is_dir()]
    if missing:
        raise FileNotFoundError(f"{gt_dir}: not a KITTI 2015 training folder (missing {', '.join(missing)})")
    return gt_dir


def gt_ids(gt_dir: Path) -> list[int]:
    """Ids of every ``%06d_10.png`` in ``disp_occ_0``; every other GT folder must hold them too."""
    ids = sorted(int(m.group(1)) for p in (gt_dir / "disp_occ_0").iterdir() if (m := _NAME.match(p.name)))
    if not ids:
        raise FileNotFoundError(f"{gt_dir / 'disp_occ_0'}: no %06d_10.png ground truth files")
    for name in kitti2015.GT_NAMES:
        for idx in ids:
            path = gt_dir / name / f"{idx:06d}_10.png"
            if not path.is_file():
                raise FileNotFoundError(f"{path}: ground truth file missing")
    return ids


def read_frame_gt(gt_dir: Path, idx: int) -> FrameGT:
    """All seven GT maps of image ``idx``; sizes must agree (error names the file)."""
    name = f"{idx:06d}_10.png"
    maps: dict[str, np.ndarray] = {}
    for key in ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1"):
        maps[key], maps[f"{key}_valid"] = kitti2015.read_disp_png(gt_dir / key / name)
    for key in ("flow_occ", "flow_noc"):
        flow, valid = kitti2015.read_flow_png(gt_dir / key / name)
        # the devkit stores (0, 0) for invalid GT flow; keep the same so stray values cannot leak in
        maps[key], maps[f"{key}_valid"] = np.where(valid[..., None], flow, 0.0).astype(np.float32), valid
    maps["obj_map"] = kitti2015.read_obj_map(gt_dir / "obj_map" / name)
    shape = maps["disp_occ_0"].shape
    for key in kitti2015.GT_NAMES:
        if maps[key].shape[:2] != shape:
            raise ValueError(
                f"{gt_dir / key / name}: size {maps[key].shape[:2]} differs from disp_occ_0 {shape}"
            )
    return FrameGT(**maps)


def _check_size(path: Path, got: tuple[int, ...], shape: tuple[int, int], kind: str) -> None:
    if tuple(got[:2]) != tuple(shape):
        raise ValueError(
            f"{path}: wrong size {got[1]}x{got[0]} px; "
            f"input must be png, {kind}, 16 bit, {shape[1]}x{shape[0]} px"
        )


def read_frame_estimate(pred_dir: str | Path, idx: int, *, shape: tuple[int, int]) -> FrameEstimate:
    """Read one image's submission files with the devkit's format check (size, 16 bit, channels)."""
    pred_dir = Path(pred_dir)
    name = f"{idx:06d}_10.png"
    paths = {d: pred_dir / d / name for d in SUBMISSION_DIRS}
    for path in paths.values():
        if not path.is_file():
            raise FileNotFoundError(f"{path}: prediction file missing")
    disp_0, disp_0_valid = kitti2015.read_disp_png(paths["disp_0"])
    _check_size(paths["disp_0"], disp_0.shape, shape, "1 channel")
    disp_1, disp_1_valid = kitti2015.read_disp_png(paths["disp_1"])
    _check_size(paths["disp_1"], disp_1.shape, shape, "1 channel")
    flow, flow_valid = kitti2015.read_flow_png(paths["flow"])
    _check_size(paths["flow"], flow.shape, shape, "3 channel")
    return FrameEstimate(
        disp_0=disp_0,
        disp_0_valid=disp_0_valid,
        disp_1=disp_1,
        disp_1_valid=disp_1_valid,
        flow=flow,
        flow_valid=flow_valid,
    )


def write_frame_estimate(out_dir: str | Path, idx: int, estimate: FrameEstimate) -> None:
    """Write one image's submission PNGs (atomic each). Non-finite values are written as missing."""
    out_dir = Path(out_dir)
    name = f"{idx:06d}_10.png"
    for key in ("disp_0", "disp_1"):
        disp = getattr(estimate, key)
        valid = getattr(estimate, f"{key}_valid") & np.isfinite(disp)
        kitti2015.write_disp_png(out_dir / key / name, disp, valid)
    flow_valid = estimate.flow_valid & np.isfinite(estimate.flow).all(axis=-1)
    kitti2015.write_flow_png(out_dir / "flow" / name, estimate.flow, flow_valid)


def is_predictions_file(pred: str | Path) -> bool:
    """Whether ``--pred`` names an HDF5 predictions file rather than a submission folder."""
    pred = Path(pred)
    return pred.is_file() or pred.suffix.lower() in (".h5", ".hdf5")


class H5Estimates:
    """The rows of an ``mmsf evaluate --save-predictions`` file by KITTI id, as ``FrameEstimate``."""

    REQUIRED = ("disparity", "disparity_next", "optical_flow", "kitti_id")

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.reader = open_predictions(self.path)
        missing = [k for k in self.REQUIRED if k not in self.reader.keys]
        if missing:
            self.reader.close()
            raise ValueError(f"{self.path}: not a saved evaluation (datasets {', '.join(missing)} missing; "
                             "write it with mmsf evaluate --save-predictions)")

        with h5py.File(self.path, "r") as fh:
            ids = [int(i) for i in fh["kitti_id"][:]]
        if len(set(ids)) != len(ids):
            raise ValueError(f"{self.path}: KITTI ids appear more than once")
        self.rows = {idx: row for row, idx in enumerate(ids)}

    def estimate(self, idx: int, *, shape: tuple[int, int]) -> FrameEstimate:
        if idx not in self.rows:
            raise FileNotFoundError(f"{self.path}: no prediction for KITTI id {idx:06d}")
        frame = self.reader[self.rows[idx]]
        disp_0, disp_1 = frame["disparity"].astype(np.float32), frame["disparity_next"].astype(np.float32)
        flow = frame["optical_flow"].astype(np.float32)
        if tuple(disp_0.shape) != tuple(shape):
            raise ValueError(f"{self.path}: KITTI id {idx:06d} is {disp_0.shape[1]}x{disp_0.shape[0]} px, "
                             f"its GT {shape[1]}x{shape[0]} px")
        return FrameEstimate(disp_0=disp_0, disp_0_valid=np.isfinite(disp_0), disp_1=disp_1,
                             disp_1_valid=np.isfinite(disp_1), flow=flow,
                             flow_valid=np.isfinite(flow).all(axis=-1))

    def close(self) -> None:
        self.reader.close()


def evaluate_folders(
    gt_dir: str | Path, pred_dir: str | Path, *, progress: bool = True, ids: str = "all"
) -> dict:
    """Score a submission folder (or an HDF5 predictions file, see the module docstring) against the GT
    folder's images (``ids``: all of them, as the devkit, or only the KITTI training ``train`` /
    held-out ``val`` ids among them); returns the pooled summary."""
    gt_dir = resolve_gt_dir(gt_dir)
    pred_dir = Path(pred_dir)
    h5 = H5Estimates(pred_dir) if is_predictions_file(pred_dir) else None
    for d in SUBMISSION_DIRS if h5 is None else ():
        if not (pred_dir / d).is_dir():
            raise FileNotFoundError(
                f"{pred_dir / d}: prediction folder missing (need {', '.join(SUBMISSION_DIRS)})"
            )
    selected = gt_ids(gt_dir)
    if ids != "all":
        keep = set(kitti2015.VALIDATION_IDS if ids == "val" else kitti2015.TRAIN_IDS)
        selected = [i for i in selected if i in keep]
    if not selected:
        raise ValueError(f"{gt_dir}: no GT image among the {ids!r} ids")
    acc = DevkitAccumulator()
    try:
        for idx in tqdm(selected, desc="kitti-eval", unit="img", disable=not progress):
            gt = read_frame_gt(gt_dir, idx)
            if h5 is None:
                estimate = read_frame_estimate(pred_dir, idx, shape=gt.shape)
            else:
                estimate = h5.estimate(idx, shape=gt.shape)
            acc.add(frame_counts(gt=gt, estimate=estimate))
    finally:
        if h5 is not None:
            h5.close()
    return acc.summary()
