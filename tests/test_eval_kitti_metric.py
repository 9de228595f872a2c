"""The KITTI devkit scene flow metric on hand-built 4x6 GT/prediction PNG folders.

Every expected number below is counted by hand from the maps drawn in the test (see the comments).
"""

from __future__ import annotations

import argparse
import importlib
import json

import numpy as np
import pytest

from mmsf.commands import kitti_eval
from mmsf.data.formats import kitti2015
from mmsf.evaluation.interpolation import interpolate_disparity, interpolate_flow
from mmsf.evaluation.metrics import disparity_outliers, flow_outliers

H, W = 4, 6


def run_kitti_eval(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    kitti_eval.add_arguments(parser)
    return kitti_eval.run(parser.parse_args(argv))


def write_gt(root, idx, *, d0, d0v, d1, d1v, fl, flv, obj, d0v_noc=None, d1v_noc=None, flv_noc=None):
    name = f"{idx:06d}_10.png"
    kitti2015.write_disp_png(root / "disp_occ_0" / name, d0, d0v)
    kitti2015.write_disp_png(root / "disp_noc_0" / name, d0, d0v if d0v_noc is None else d0v_noc)
    kitti2015.write_disp_png(root / "disp_occ_1" / name, d1, d1v)
    kitti2015.write_disp_png(root / "disp_noc_1" / name, d1, d1v if d1v_noc is None else d1v_noc)
    kitti2015.write_flow_png(root / "flow_occ" / name, fl, flv)
    kitti2015.write_flow_png(root / "flow_noc" / name, fl, flv if flv_noc is None else flv_noc)
    kitti2015.write_obj_map(root / "obj_map" / name, obj)


def write_pred(root, idx, *, d0, d1, fl, d0v=None, d1v=None, flv=None):
    name = f"{idx:06d}_10.png"
    ones = np.ones((H, W), bool)
    kitti2015.write_disp_png(root / "disp_0" / name, d0, ones if d0v is None else d0v)
    kitti2015.write_disp_png(root / "disp_1" / name, d1, ones if d1v is None else d1v)
    kitti2015.write_flow_png(root / "flow" / name, fl, ones if flv is None else flv)


def full(value, shape=(H, W)):
    return np.full(shape, value, np.float32)


def flow_field(u, v):
    return np.stack([full(u), full(v)], axis=-1)


def image_a(gt_root, pred_root, idx=0):
    """Dense prediction with four outliers (coordinates are (row, col)).

    disp_0: GT 50 (occ invalid at (3,5); noc also at (2,3)); est 60 at (0,0) [outlier, fg],
            53 at (0,1) [err exactly 3: no], 52.5 at (1,2) [no], 40 at (2,3) [outlier, bg].
    disp_1: GT 40 (noc invalid in row 0); est 30 at (3,0) [outlier, bg].
    flow:   GT (10, 0) (invalid at (1,4)); est (10, 5) at (1,1) [outlier, fg], (12, 0) at (3,0) [no].
    obj_map: fg (id 3) at rows 0-1, cols 0-1.
    """
    ones = np.ones((H, W), bool)
    d0v = ones.copy()
    d0v[3, 5] = False
    d0v_noc = d0v.copy()
    d0v_noc[2, 3] = False
    d1v_noc = ones.copy()
    d1v_noc[0] = False
    flv = ones.copy()
    flv[1, 4] = False
    obj = np.zeros((H, W), np.uint8)
    obj[:2, :2] = 3
    write_gt(
        gt_root,
        idx,
        d0=full(50),
        d0v=d0v,
        d1=full(40),
        d1v=ones,
        fl=flow_field(10, 0),
        flv=flv,
        obj=obj,
        d0v_noc=d0v_noc,
        d1v_noc=d1v_noc,
    )
    d0 = full(50)
    d0[0, 0], d0[0, 1], d0[1, 2], d0[2, 3], d0[3, 5] = 60, 53, 52.5, 40, 10
    d1 = full(40)
    d1[3, 0] = 30
    fl = flow_field(10, 0)
    fl[1, 1] = (10, 5)
    fl[3, 0] = (12, 0)
    fl[1, 4] = (100, 100)
    write_pred(pred_root, idx, d0=d0, d1=d1, fl=fl)


def image_b(gt_root, pred_root, idx=1):
    """Only two valid disp_0 GT pixels (20 px at (0,0), (0,1)); est 30 at (0,0): D1 = 1/2."""
    none = np.zeros((H, W), bool)
    d0v = none.copy()
    d0v[0, :2] = True
    write_gt(
        gt_root,
        idx,
        d0=full(20),
        d0v=d0v,
        d1=full(20),
        d1v=none,
        fl=flow_field(0, 0),
        flv=none,
        obj=np.zeros((H, W), np.uint8),
    )
    d0 = full(20)
    d0[0, 0] = 30
    write_pred(pred_root, idx, d0=d0, d1=full(20), fl=flow_field(0, 0))


def evaluate(tmp_path, *builders, extra=()):
    gt_root, pred_root = tmp_path / "gt" / "training", tmp_path / "pred"
    for idx, build in enumerate(builders):
        build(gt_root, pred_root, idx)
    out = tmp_path / "metrics.json"
    assert run_kitti_eval(["--gt", str(gt_root), "--pred", str(pred_root), "--out", str(out), "--quiet",
                           *extra]) == 0
    return json.loads(out.read_text())


def pct(a, b):
    return 100.0 * a / b


def test_outlier_rule_ties():
    gt = np.array([80.0, 80.0, 10.0, 10.0, 100.0], np.float32)
    est = np.array([84.0, 83.99, 13.0, 13.01, 104.0], np.float32)
    # exact 5 % tie counts (float32 relative error); exactly 3 px never; 4 % with 4 px is no outlier
    assert disparity_outliers(gt=gt, estimate=est).tolist() == [True, False, False, True, False]
    gt_f = np.array([[0.0, 80.0], [0.0, 10.0], [0.0, 0.0], [6.0, 8.0]], np.float32)
    est_f = np.array([[0.0, 84.0], [0.0, 13.0], [3.0, 0.5], [6.0, 8.0]], np.float32)
    # zero GT flow: any error above 3 px is an outlier (relative error infinite)
    assert flow_outliers(gt=gt_f, estimate=est_f).tolist() == [True, False, True, False]


def test_single_image_hand_counts(tmp_path):
    m = evaluate(tmp_path, image_a)
    assert m["num_images"] == 1
    occ, noc = m["occ"], m["noc"]
    assert occ["D1"] == pytest.approx({"bg": pct(1, 19), "fg": pct(1, 4), "all": pct(2, 23)})
    assert noc["D1"] == pytest.approx({"bg": 0.0, "fg": pct(1, 4), "all": pct(1, 22)})
    assert occ["D2"] == pytest.approx({"bg": pct(1, 20), "fg": 0.0, "all": pct(1, 24)})
    assert noc["D2"] == pytest.approx({"bg": pct(1, 16), "fg": 0.0, "all": pct(1, 18)})
    assert occ["Fl"] == pytest.approx({"bg": 0.0, "fg": pct(1, 4), "all": pct(1, 23)})
    # SF only where all three GT valid: 22 px (occ) and 15 px (noc); union of the four outliers
    assert occ["SF"] == pytest.approx({"bg": pct(2, 18), "fg": pct(2, 4), "all": pct(4, 22)})
    assert noc["SF"] == pytest.approx({"bg": pct(1, 13), "fg": pct(1, 2), "all": pct(2, 15)})
    # dense prediction: results equal, density 100 %
    assert m["occ_result"] == occ and m["noc_result"] == noc
    assert m["density"] == pytest.approx(100.0)
    assert m["counts"]["occ"]["SF"]["all"] == {
        "errors": 4,
        "pixels": 22,
        "errors_result": 4,
        "pixels_result": 22,
    }


def test_pooling_over_images_differs_from_mean_of_rates(tmp_path):
    m = evaluate(tmp_path, image_a, image_b)
    assert m["num_images"] == 2
    assert m["occ"]["D1"]["all"] == pytest.approx(pct(3, 25))  # pooled: (2 + 1) / (23 + 2)
    mean_of_rates = (pct(2, 23) + pct(1, 2)) / 2
    assert abs(m["occ"]["D1"]["all"] - mean_of_rates) > 10
    assert m["occ"]["D1"]["bg"] == pytest.approx(pct(2, 21))
    assert m["occ"]["D2"]["all"] == pytest.approx(pct(1, 24))  # image b has no D2 GT: adds nothing
    assert m["occ"]["SF"]["all"] == pytest.approx(pct(4, 22))


def test_interpolation_rows():
    nan = np.nan
    disp = np.array([[5, nan, nan, 3, nan, 7], [nan, nan, 4, 6, nan, nan]], np.float32)
    got = interpolate_disparity(np.nan_to_num(disp), np.isfinite(disp))
    assert got.tolist() == [[5, 3, 3, 3, 3, 7], [4, 4, 4, 6, 6, 6]]  # interior: min; border: nearest


def test_interpolation_invalid_rows_above_below_interior():
    disp = np.zeros((5, 3), np.float32)
    valid = np.zeros((5, 3), bool)
    disp[1], valid[1] = [1, 2, 3], True
    disp[3], valid[3] = [7, 8, 9], [True, False, True]
    got = interpolate_disparity(disp, valid)
    assert got.tolist() == [[1, 2, 3], [1, 2, 3], [-1, -1, -1], [7, 7, 9], [7, 7, 9]]
    assert (interpolate_disparity(disp, np.zeros_like(valid)) == -1).all()


def test_flow_interpolation_u_v_independent():
    flow = np.zeros((3, 3, 2), np.float32)
    valid = np.zeros((3, 3), bool)
    flow[0, 0], flow[0, 2] = (1, 9), (5, 2)
    valid[0, [0, 2]] = True
    got, filled = interpolate_flow(flow, valid)
    assert got[0, 1].tolist() == [1, 2]  # each component takes its own min
    assert got[2].tolist() == got[0].tolist() and filled.all()
    empty, filled = interpolate_flow(flow, np.zeros_like(valid))
    assert (empty == 0).all() and not filled.any()


def test_empty_prediction(tmp_path):
    """Empty estimates read as -1 px / (0, 0): GT 2.5 and 3.0 px are outliers, 2.0 px is not."""

    def build(gt_root, pred_root, idx):
        ones = np.ones((H, W), bool)
        d0 = full(2.0)
        d0[0, 0], d0[0, 1], d0[0, 2] = 2.5, 3.0, 10.0
        fl = flow_field(2, 2)  # |.| = 2.83 < 3: no outlier against (0, 0)
        fl[1, 0] = (3, 0)  # exactly 3 px: no
        fl[1, 1] = (0, 3.015625)  # just above 3 px: outlier
        write_gt(
            gt_root,
            idx,
            d0=d0,
            d0v=ones,
            d1=full(1.0),
            d1v=ones,
            fl=fl,
            flv=ones,
            obj=np.zeros((H, W), np.uint8),
        )
        none = np.zeros((H, W), bool)
        write_pred(pred_root, idx, d0=full(0), d1=full(0), fl=flow_field(0, 0), d0v=none, d1v=none, flv=none)

    m = evaluate(tmp_path, build, extra=["--allow-empty"])  # refused without it (tests/test_reliability_*)
    assert m["empty_submission"] is True
    assert m["occ"]["D1"]["all"] == pytest.approx(pct(3, 24))
    assert m["occ"]["D2"]["all"] == 0.0  # GT 1 px vs -1: err 2
    assert m["occ"]["Fl"]["all"] == pytest.approx(pct(1, 24))
    assert m["occ_result"]["D1"]["all"] == 0.0  # no valid estimate: empty set gives 0
    assert m["density"] == 0.0


def test_sparse_prediction_result_and_density(tmp_path):
    """disp_0 est: row 0 [20, -, -, 30, -, -], row 1 empty, row 2 [-, 20 x5], row 3 empty; GT 20.

    After interpolation: row 0 [20, 20, 20, 30, 30, 30] (3 outliers), row 1 stays -1 (6 outliers),
    rows 2-3 all 20. Originally valid: 7 px with 1 outlier. Flow est misses row 3 only.
    """

    def build(gt_root, pred_root, idx):
        ones = np.ones((H, W), bool)
        write_gt(
            gt_root,
            idx,
            d0=full(20),
            d0v=ones,
            d1=full(20),
            d1v=ones,
            fl=flow_field(1, 1),
            flv=ones,
            obj=np.zeros((H, W), np.uint8),
        )
        d0 = full(20)
        d0[0, 3] = 30
        d0v = np.zeros((H, W), bool)
        d0v[0, [0, 3]] = True
        d0v[2, 1:] = True
        flv = ones.copy()
        flv[3] = False
        write_pred(pred_root, idx, d0=d0, d1=full(20), fl=flow_field(1, 1), d0v=d0v, flv=flv)

    m = evaluate(tmp_path, build)
    assert m["occ"]["D1"]["all"] == pytest.approx(pct(9, 24))
    assert m["occ_result"]["D1"]["all"] == pytest.approx(pct(1, 7))
    assert m["density_per_metric"]["occ"]["D1"] == pytest.approx(pct(7, 24))
    assert m["occ"]["Fl"]["all"] == 0.0 and m["density_per_metric"]["occ"]["Fl"] == pytest.approx(75.0)
    # SF: result and density follow the disp_0 estimate's validity
    assert m["occ"]["SF"]["all"] == pytest.approx(pct(9, 24))
    assert m["occ_result"]["SF"]["all"] == pytest.approx(pct(1, 7))
    assert m["density"] == pytest.approx(pct(7, 24))


def test_format_errors_name_the_file(tmp_path):
    gt_root, pred_root = tmp_path / "gt", tmp_path / "pred"
    image_a(gt_root, pred_root)
    argv = ["--gt", str(gt_root), "--pred", str(pred_root), "--out", str(tmp_path / "m.json"), "--quiet"]
    flow_png = pred_root / "flow" / "000000_10.png"
    flow_png.unlink()
    with pytest.raises(FileNotFoundError, match="flow/000000_10.png"):
        run_kitti_eval(argv)
    kitti2015.write_disp_png(flow_png, full(1))  # 1 channel instead of 3
    with pytest.raises(ValueError, match="flow/000000_10.png.*channel"):
        run_kitti_eval(argv)
    kitti2015.write_flow_png(flow_png, flow_field(10, 0))
    kitti2015.write_disp_png(pred_root / "disp_1" / "000000_10.png", full(40, (H, W + 1)))
    with pytest.raises(ValueError, match="disp_1/000000_10.png: wrong size"):
        run_kitti_eval(argv)
    import cv2

    cv2.imwrite(str(pred_root / "disp_1" / "000000_10.png"), np.full((H, W), 40, np.uint8))
    with pytest.raises(ValueError, match="disp_1/000000_10.png.*16-bit"):
        run_kitti_eval(argv)
    assert not (tmp_path / "m.json").exists()


def test_real_cli_prints_table(tmp_path, capsys):
    cli = importlib.import_module("mmsf.cli")
    # every command of the pipeline table is reachable through the real parser
    for name in ("evaluate", "export-kitti", "kitti-eval", "infer", "make-baseline", "synth-wsvd"):
        with pytest.raises(SystemExit) as exit_info:
            cli.build_parser().parse_args([name, "--help"])
        assert exit_info.value.code == 0
        assert f"usage: mmsf {name}" in capsys.readouterr().out
    gt_root, pred_root = tmp_path / "gt", tmp_path / "pred"
    image_a(gt_root, pred_root)
    out = tmp_path / "m.json"
    assert cli.main(["kitti-eval", "--gt", str(gt_root), "--pred", str(pred_root), "--out", str(out)]) == 0
    assert "SF-all" in capsys.readouterr().out
    assert json.loads(out.read_text())["occ"]["SF"]["all"] == pytest.approx(pct(4, 22))
    (pred_root / "disp_0" / "000000_10.png").unlink()
    assert cli.main(["kitti-eval", "--gt", str(gt_root), "--pred", str(pred_root), "--out", str(out)]) == 2
    assert "disp_0/000000_10.png" in capsys.readouterr().err


def test_ids_restrict_scoring_to_the_held_out_ids(tmp_path):
    gt_root, pred_root = tmp_path / "gt" / "training", tmp_path / "pred"
    image_a(gt_root, pred_root, idx=2)  # 2 is one of the 40 validation ids
    image_b(gt_root, pred_root, idx=1)
    (pred_root / "disp_0" / "000001_10.png").unlink()  # a prediction only for the val id is complete
    out = tmp_path / "m.json"
    with pytest.raises(FileNotFoundError, match="000001_10.png: prediction file missing"):
        run_kitti_eval(["--gt", str(gt_root), "--pred", str(pred_root), "--out", str(out), "--quiet"])
    assert run_kitti_eval(["--gt", str(gt_root), "--pred", str(pred_root), "--out", str(out), "--quiet",
                           "--ids", "val"]) == 0
    val = json.loads(out.read_text())
    alone = evaluate(tmp_path / "alone", image_a)
    assert val["num_images"] == 1 and val["ids"] == "val"
    assert val["occ"] == alone["occ"]
