"""`evaluate`, `export-kitti` and `make-baseline` scored against numbers counted by hand from the GT.

A KITTI 2015 tree of three scenes (random GT in the official encodings, sharded through the
`shard-kitti2015` command) is evaluated with models whose outputs are known in closed form:

* the constant baseline (one disparity everywhere, zero scene flow): EPE is the mean GT flow length,
  abs rel and D1 follow from the GT disparities alone;
* a stub whose time step t predicts disparity ``DISP[t]`` and scene flow ``(0, 0, SF_Z[t])``
  everywhere: the metrics must come from the last step (centre frame 10) and the temporal
  consistency from the last two (it is then exactly ``SF_Z[2] - SF_Z[1]``).

Expected values are computed here in float64 from the decoded GT PNGs and the pinhole geometry, not
with the package's metric code. No network runs, so every test takes well under a second or two.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from evalpred_fixtures import GT_HW, run_command, write_gt, write_png  # GT_HW: the original image size
from torch import nn
from train_fixtures import empty_shard_set

from mmsf.commands import evaluate, export_kitti, make_baseline, shard_kitti2015
from mmsf.data.formats import kitti2015
from mmsf.data.formats.kitti_raw import write_calib_cam_to_cam
from mmsf.data.shards.index import write_shard_set
from mmsf.data.shards.kitti2015 import make_kitti2015_sample
from mmsf.evaluation import evaluator, loading, metrics
from mmsf.models import build_model, load_checkpoint
from mmsf.models.checkpoint import read_record, save_checkpoint
from mmsf.models.outputs import SceneFlowOutput

NET_HW = (32, 96)
FX, CX, CY = 70.0, 49.5, 19.5
K = np.array([[FX, 0.0, CX], [0.0, FX, CY], [0.0, 0.0, 1.0]])
BASELINE = 0.54
IDS = (0, 1, 2)
CONSTANT = 0.1234  # constant disparity as a fraction of the width: 12.34 px at GT width (never a tie)
DISP = (0.0517, 0.1017, 0.1517)  # stub disparity per time step (centres 08, 09, 10)
SF_Z = (0.1, 0.4, 0.9)  # stub forward scene flow z per time step (m)


def make_tree(root):
    """data_scene_flow (GT), data_scene_flow_multiview (frames 07..11), data_scene_flow_calib."""
    h, w = GT_HW
    train = root / "data_scene_flow" / "training"
    for idx in IDS:
        rng = np.random.default_rng(40 + idx)  # draws the GT, then the frames
        write_gt(train, idx, rng=rng, obj_columns=(30 + 10 * idx, 60 + 10 * idx))
        for view in (2, 3):
            for frame in range(7, 12):
                img = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
                write_png(kitti2015.multiview_image_path(root, idx, view, frame), img)
        calib = root / "data_scene_flow_calib" / "training" / "calib_cam_to_cam" / f"{idx:06d}.txt"
        calib.parent.mkdir(parents=True, exist_ok=True)
        write_calib_cam_to_cam(calib, k=K, baseline=BASELINE, image_size=(w, h))
    return root


def read_gt(root, idx):
    paths = kitti2015.scene_paths(root, idx)
    gt = {}
    for name in ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1"):
        gt[name], gt[f"{name}_valid"] = kitti2015.read_disp_png(paths[name])
    for name in ("flow_occ", "flow_noc"):
        gt[name], gt[f"{name}_valid"] = kitti2015.read_flow_png(paths[name])
    gt["obj_map"] = kitti2015.read_obj_map(paths["obj_map"])
    return {k: v.astype(np.float64) if v.dtype == np.float32 else v for k, v in gt.items()}


class Tally:
    """Hand counts pooled over images; ``ambiguous`` counts pixels within ``margin`` px of the 3 px
    threshold, where float32 rounding in the evaluator may legitimately decide the other way."""

    def __init__(self, margin=1e-4):
        self.margin = margin
        self.c = {}

    def add(self, name, value, n=1):
        self.c[name] = self.c.get(name, 0) + value
        self.c[f"{name}/n"] = self.c.get(f"{name}/n", 0) + n

    def outliers(self, name, err, gt_mag, valid, region):
        bad = (err > 3.0) & (err > 0.05 * gt_mag)
        self.add(name, int(np.count_nonzero(bad & valid & region)), int(np.count_nonzero(valid & region)))
        self.c[f"{name}/ambiguous"] = self.c.get(f"{name}/ambiguous", 0) + int(
            np.count_nonzero((np.abs(err - 3.0) < self.margin) & valid & region)
        )
        return bad

    def rate(self, name):
        return 100.0 * self.c[name] / self.c[f"{name}/n"]

    def mean(self, name):
        return self.c[name] / self.c[f"{name}/n"]


def expected_metrics(root, ids, *, disp_fraction, sf_z, sf_z_previous=None):
    """What the devkit rules give for a prediction of ``disp_fraction`` x width and scene flow (0, 0, sf_z)
    everywhere, counted in float64 from the GT PNGs with the released evaluation's geometry."""
    h, w = GT_HW
    d = disp_fraction * w
    z_now = min(max(FX * BASELINE / (d + 1e-4), 1e-3), 80.0)  # depth of frame 10
    z_next = z_now + sf_z
    disp_1 = FX * BASELINE / z_next  # the point's disparity at t+1, in frame-10 pixels
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    shrink = z_now / z_next - 1.0  # a point moving along z slides towards the principal point
    flow = np.stack([(u - CX) * shrink, (v - CY) * shrink], axis=-1)
    t = Tally()
    for idx in ids:
        gt = read_gt(root, idx)
        fg = gt["obj_map"] != 0
        for split in ("occ", "noc"):
            d0, d0v = gt[f"disp_{split}_0"], gt[f"disp_{split}_0_valid"]
            d1, d1v = gt[f"disp_{split}_1"], gt[f"disp_{split}_1_valid"]
            fl, flv = gt[f"flow_{split}"], gt[f"flow_{split}_valid"]
            err_fl = np.linalg.norm(fl - flow, axis=-1)
            sfv = d0v & d1v & flv
            for region, mask in (("all", np.ones_like(fg)), ("bg", ~fg), ("fg", fg)):
                o1 = t.outliers(f"{split}/D1/{region}", np.abs(d0 - d), np.abs(d0), d0v, mask)
                o2 = t.outliers(f"{split}/D2/{region}", np.abs(d1 - disp_1), np.abs(d1), d1v, mask)
                o3 = t.outliers(f"{split}/Fl/{region}", err_fl, np.linalg.norm(fl, axis=-1), flv, mask)
                t.add(f"{split}/SF/{region}", int(np.count_nonzero((o1 | o2 | o3) & sfv & mask)),
                      int(np.count_nonzero(sfv & mask)))
            t.add(f"EPE/{split}", float(err_fl[flv].sum()), int(np.count_nonzero(flv)))
        gt_depth = FX * BASELINE / gt["disp_occ_0"][gt["disp_occ_0_valid"]]
        t.add("abs_rel", float((np.abs(z_now - gt_depth) / gt_depth).sum()), gt_depth.size)
        t.add("sq_rel", float(((z_now - gt_depth) ** 2 / gt_depth).sum()), gt_depth.size)
        t.add("sq", float(((z_now - gt_depth) ** 2).sum()), gt_depth.size)
        if sf_z_previous is not None:
            valid = gt["flow_occ_valid"]
            qx = u[valid] - gt["flow_occ"][valid][:, 0]
            qy = v[valid] - gt["flow_occ"][valid][:, 1]
            inside = int(np.count_nonzero((qx >= 0) & (qx <= w - 1) & (qy >= 0) & (qy <= h - 1)))
            t.add("tc", abs(sf_z - sf_z_previous) * inside, inside)
    return t


def assert_matches(m, t, *, tc=None):
    """The metrics JSON ``m`` equals the hand tally ``t`` (counts exactly, up to ambiguous pixels)."""
    for split in ("occ", "noc"):
        for metric in ("D1", "D2", "Fl", "SF"):
            for region in ("all", "bg", "fg"):
                got = m["counts"][split][metric][region]
                name = f"{split}/{metric}/{region}"
                assert got["pixels"] == t.c[f"{name}/n"], name
                slack = t.c.get(f"{name}/ambiguous", 0) + (
                    sum(t.c[f"{split}/{x}/{region}/ambiguous"] for x in ("D1", "D2", "Fl"))
                    if metric == "SF" else 0
                )
                assert abs(got["errors"] - t.c[name]) <= slack, (name, got, t.c[name], slack)
                tolerance = 100.0 * slack / got["pixels"] + 1e-9
                assert m[split][metric][region] == pytest.approx(t.rate(name), abs=tolerance)
        assert m["EPE"][split] == pytest.approx(t.mean(f"EPE/{split}"), rel=1e-5)
    assert m["depth"]["pixels"] == t.c["abs_rel/n"]
    assert m["depth"]["abs_rel"] == pytest.approx(t.mean("abs_rel"), rel=1e-5)
    assert m["depth"]["sq_rel"] == pytest.approx(t.mean("sq_rel"), rel=1e-5)
    assert m["depth"]["rmse"] == pytest.approx(np.sqrt(t.mean("sq")), rel=1e-5)
    if tc is None:
        return
    assert m["temporal_consistency"]["pixels"] == t.c["tc/n"] > 0
    assert m["temporal_consistency"]["aepe_m"] == pytest.approx(tc, rel=1e-5)


class StepCodedModel(nn.Module):
    """Time step t predicts disparity ``DISP[t]`` (fraction of the width) and scene flow (0, 0, SF_Z[t])
    everywhere, at the network's four scales (sizes rounded up like the encoder's). Records its inputs."""

    def __init__(self):
        super().__init__()
        self.inputs, self.intrinsics = [], []

    def forward(self, frames, intrinsics):
        self.inputs.append(frames.detach().clone())
        self.intrinsics.append(intrinsics.detach().clone())
        b, t, _, h, w = frames.shape
        steps = t - 2
        disp = torch.tensor(DISP[:steps], dtype=frames.dtype).view(1, steps, 1, 1, 1)
        z = torch.tensor(SF_Z[:steps], dtype=frames.dtype).view(1, steps, 1, 1)
        out_d, out_sf = [], []
        for s in range(4):
            hs, ws = -(-h // 2**s), -(-w // 2**s)
            out_d.append(disp.expand(b, steps, 1, hs, ws).clone())
            sf = frames.new_zeros(b, steps, 3, hs, ws)
            sf[:, :, 2] = z
            out_sf.append(sf)
        return SceneFlowOutput(disparity=out_d, sceneflow_forward=out_sf,
                               sceneflow_backward=[-x for x in out_sf])


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = make_tree(tmp_path_factory.mktemp("hand"))
    shards = root / "shards"
    assert run_command(shard_kitti2015, ["--root", str(root), "--ids", "all", "--num-scenes", str(len(IDS)),
                                         "--out", str(shards), "--shards", "2", "--no-progress"]) == 0
    ckpt = root / "constant.ckpt"
    config = {"val_data": {"height": NET_HW[0], "width": NET_HW[1]}}
    save_checkpoint(ckpt, model=build_model("constant", disparity=CONSTANT), extra={"config": config})
    return {"root": root, "shards": shards, "ckpt": ckpt}


def stub_loader(stub):
    """A stand-in for ``loading.load_model``: ``stub`` as the model, the checkpoint's record with
    a stored config that gives the network resolution ``NET_HW``."""
    def load_model(checkpoint, device):
        config = {"val_data": {"height": NET_HW[0], "width": NET_HW[1]}}
        return stub, dataclasses.replace(read_record(checkpoint), extra={"config": config})
    return load_model


def _evaluate(world, out, *extra):
    argv = ["--checkpoint", str(world["ckpt"]), "--data", str(world["shards"]), "--device", "cpu",
            "--quiet", "--out", str(out), "--runtime-repeats", "0", *extra]
    assert run_command(evaluate, argv) == 0
    return json.loads(out.read_text())


def _index_order(shards):
    """KITTI ids in the order the evaluation reads them (index order of the shard set)."""
    index = json.loads((shards / "index.json").read_text())
    return [int(k.split("-")[1]) for s in index["shards"] for k in s["samples"]]


def test_constant_checkpoint_scores_the_hand_counted_values(world, tmp_path):
    m = _evaluate(world, tmp_path / "m.json")
    assert m["num_images"] == len(IDS) and m["flip_postprocess"] is True and m["runtime"] is None
    t = expected_metrics(world["root"], IDS, disp_fraction=CONSTANT, sf_z=0.0)
    assert_matches(m, t)
    # zero scene flow: the flow error is the GT flow's length, averaged over GT pixels
    lengths = [np.linalg.norm(g["flow_occ"][g["flow_occ_valid"]], axis=-1)
               for g in (read_gt(world["root"], i) for i in IDS)]
    assert m["EPE"]["occ"] == pytest.approx(np.concatenate(lengths).mean(), rel=1e-5)
    assert m["temporal_consistency"]["aepe_m"] == 0.0  # two equal (zero) estimates
    assert 20 < m["occ"]["D1"]["all"] < 90  # the GT spans 5..30 px around the 12.34 px guess


def test_metrics_read_the_last_step_and_consistency_the_two_last(world, tmp_path, monkeypatch):
    stub = StepCodedModel()
    monkeypatch.setattr(loading, "load_model", stub_loader(stub))
    m = _evaluate(world, tmp_path / "m.json", "--no-flip-pp")
    t = expected_metrics(world["root"], IDS, disp_fraction=DISP[2], sf_z=SF_Z[2], sf_z_previous=SF_Z[1])
    assert_matches(m, t, tc=SF_Z[2] - SF_Z[1])
    assert m["flip_postprocess"] is False
    # --no-flip-pp: one plain forward per image on the 5 frames 07..11 at the network resolution
    assert len(stub.inputs) == len(IDS) and all(x.shape == (1, 5, 3, *NET_HW) for x in stub.inputs)


def test_flip_postprocessing_runs_the_mirrored_clip(world, tmp_path, monkeypatch):
    stub = StepCodedModel()
    monkeypatch.setattr(loading, "load_model", stub_loader(stub))
    m = _evaluate(world, tmp_path / "m.json", "--max-samples", "1")
    assert m["flip_postprocess"] is True and m["num_images"] == 1
    assert len(stub.inputs) == 2 and torch.equal(stub.inputs[1], torch.flip(stub.inputs[0], dims=[-1]))
    first = _index_order(world["shards"])[:1]
    t = expected_metrics(world["root"], first, disp_fraction=DISP[2], sf_z=SF_Z[2], sf_z_previous=SF_Z[1])
    assert_matches(m, t, tc=SF_Z[2] - SF_Z[1])  # uniform fields are their own mirror image


def test_max_samples_scores_only_the_first_images(world, tmp_path):
    m = _evaluate(world, tmp_path / "m.json", "--max-samples", "2", "--no-flip-pp")
    assert m["num_images"] == 2
    t = expected_metrics(world["root"], _index_order(world["shards"])[:2], disp_fraction=CONSTANT, sf_z=0.0)
    assert_matches(m, t)


def test_export_writes_the_constant_prediction_and_honours_max_samples(world, tmp_path):
    out = tmp_path / "sub"
    argv = ["--checkpoint", str(world["ckpt"]), "--data", str(world["shards"]), "--device", "cpu", "--quiet",
            "--out", str(out)]
    assert run_command(export_kitti, [*argv, "--no-flip-pp", "--max-samples", "2"]) == 0
    first = sorted(_index_order(world["shards"])[:2])
    record = json.loads((out / "export.json").read_text())
    assert record["kitti_ids"] == first and record["flip_postprocess"] is False
    assert record["input_hw"] == list(NET_HW)
    for folder in ("disp_0", "disp_1", "flow"):
        assert sorted(p.name for p in (out / folder).iterdir()) == [f"{i:06d}_10.png" for i in first]
    disp, valid = kitti2015.read_disp_png(out / "disp_0" / f"{first[0]:06d}_10.png")
    assert valid.all() and np.allclose(disp, CONSTANT * GT_HW[1], atol=1 / 256)
    disp_1, _ = kitti2015.read_disp_png(out / "disp_1" / f"{first[0]:06d}_10.png")
    assert np.allclose(disp_1, CONSTANT * GT_HW[1], atol=1 / 256)  # zero scene flow: depth unchanged
    flow, flow_valid = kitti2015.read_flow_png(out / "flow" / f"{first[0]:06d}_10.png")
    assert flow_valid.all() and np.abs(flow).max() <= 1 / 64


def test_kitti_eval_scores_the_exported_constant_like_the_hand_count(world, tmp_path):
    """The exported PNGs, scored by kitti-eval against the tree's GT: D1 and Fl as counted by hand for
    the disparity the PNG holds (12.34 px to 1/256 px) and zero flow."""
    from mmsf.commands import kitti_eval

    sub = tmp_path / "sub"
    argv = ["--checkpoint", str(world["ckpt"]), "--data", str(world["shards"]), "--device", "cpu", "--quiet"]
    assert run_command(export_kitti, [*argv, "--out", str(sub)]) == 0
    disp, _ = kitti2015.read_disp_png(sub / "disp_0" / "000000_10.png")
    assert np.ptp(disp) == 0 and abs(disp[0, 0] - CONSTANT * GT_HW[1]) <= 1 / 256
    gt = world["root"] / "data_scene_flow" / "training"
    assert run_command(kitti_eval, ["--gt", str(gt), "--pred", str(sub), "--out", str(tmp_path / "k.json"),
                                    "--quiet"]) == 0
    k = json.loads((tmp_path / "k.json").read_text())
    t = expected_metrics(world["root"], IDS, disp_fraction=float(disp[0, 0]) / GT_HW[1], sf_z=0.0)
    for split in ("occ", "noc"):
        for metric in ("D1", "Fl"):
            for region in ("all", "bg", "fg"):
                name = f"{split}/{metric}/{region}"
                got = k["counts"][split][metric][region]
                assert got["pixels"] == t.c[f"{name}/n"], name
                assert abs(got["errors"] - t.c[name]) <= t.c[f"{name}/ambiguous"], (name, got, t.c[name])


@pytest.mark.parametrize("flip", [True, False])
def test_export_flip_postprocessing_flag_reaches_the_model(world, tmp_path, monkeypatch, flip):
    stub = StepCodedModel()
    monkeypatch.setattr(loading, "load_model", stub_loader(stub))
    out = tmp_path / "sub"
    argv = ["--checkpoint", str(world["ckpt"]), "--data", str(world["shards"]), "--device", "cpu", "--quiet",
            "--out", str(out), "--max-samples", "1", *([] if flip else ["--no-flip-pp"])]
    assert run_command(export_kitti, argv) == 0
    assert json.loads((out / "export.json").read_text())["flip_postprocess"] is flip
    assert len(stub.inputs) == (2 if flip else 1)  # the mirrored clip runs only with flip post-processing
    idx = json.loads((out / "export.json").read_text())["kitti_ids"][0]
    disp, _ = kitti2015.read_disp_png(out / "disp_0" / f"{idx:06d}_10.png")
    assert np.allclose(disp, DISP[2] * GT_HW[1], atol=1 / 256)  # the last time step (centre frame 10)


def _one_scene_set(world, out, keys):
    """A shard set whose samples are scene 0 under the given keys."""
    def sample(i):
        return {**make_kitti2015_sample(world["root"], 0), "__key__": keys[i]}

    write_shard_set(out_dir=out, keys=keys, make_sample=sample, num_shards=1, seed=0, extra={},
                    progress=False)
    return out


def test_duplicate_kitti_id_is_an_error(world, tmp_path):
    data = _one_scene_set(world, tmp_path / "dup", ["kitti2015-000000", "kitti2015-0000000"])
    with pytest.raises(ValueError, match="KITTI id 0 appears twice"):
        run_command(export_kitti, ["--checkpoint", str(world["ckpt"]), "--data", str(data), "--device", "cpu",
                                   "--quiet", "--out", str(tmp_path / "sub")])


def test_empty_shard_set_is_an_error(world, tmp_path):
    data = _one_scene_set(world, tmp_path / "empty", ["kitti2015-000000"])
    empty_shard_set(data)
    common = ["--checkpoint", str(world["ckpt"]), "--data", str(data), "--device", "cpu", "--quiet"]
    with pytest.raises(ValueError, match="no samples evaluated"):
        run_command(evaluate, [*common, "--out", str(tmp_path / "m.json")])
    with pytest.raises(ValueError, match="no samples exported"):
        run_command(export_kitti, [*common, "--out", str(tmp_path / "sub")])
    assert not (tmp_path / "m.json").exists()


def test_accumulator_pools_hand_values():
    """EvaluationAccumulator on two tiny frames: pooled sums, not means of per-image means."""
    def frame(h, w, *, disp, flow, valid):
        ones = np.ones((h, w), bool)
        return metrics.FrameGT(
            disp_occ_0=disp, disp_occ_0_valid=valid, disp_occ_1=disp, disp_occ_1_valid=valid,
            disp_noc_0=disp, disp_noc_0_valid=valid, disp_noc_1=disp, disp_noc_1_valid=valid,
            flow_occ=flow, flow_occ_valid=ones, flow_noc=flow, flow_noc_valid=ones,
            obj_map=np.zeros((h, w), np.int64))

    def prediction(disp_px, depth, flow, sf, sf_prev):
        h, w = depth.shape
        return evaluator.ClipPrediction(key="k", disp_0=np.full((h, w), disp_px, np.float32),
                                        disp_1=np.full((h, w), disp_px, np.float32), depth=depth,
                                        flow=flow, sceneflow=sf, sceneflow_previous=sf_prev)

    acc = evaluator.EvaluationAccumulator()
    # image 1: 1x2, GT disparity 10 and 20 px (depth fx*b/d = 5.4 and 2.7 m at fx 100), predicted 10 px
    # everywhere (depth 5.4 m); GT flow (3, 4) and (0, 0), predicted (0, 0): EPE 5 and 0
    gt1 = frame(1, 2, disp=np.array([[10.0, 20.0]], np.float32),
                flow=np.array([[[3, 4], [0, 0]]], np.float32), valid=np.ones((1, 2), bool))
    sf = np.zeros((1, 2, 3), np.float32)
    prev = np.zeros((1, 2, 3), np.float32)
    prev[..., 0] = 1.0  # 1 m apart; GT flow (3, 4) points outside the 1x2 image, (0, 0) stays inside
    acc.add(gt=gt1, pred=prediction(10.0, np.full((1, 2), 5.4, np.float32), np.zeros((1, 2, 2), np.float32),
                                    sf, prev), fx=100.0)
    # image 2: 1x1 (one pixel of a 1x2 map invalid), GT 10 px, predicted 40 px (depth 1.35 m); EPE 2
    gt2 = frame(1, 2, disp=np.array([[10.0, 10.0]], np.float32), flow=np.zeros((1, 2, 2), np.float32),
                valid=np.array([[True, False]]))
    flow2 = np.zeros((1, 2, 2), np.float32)
    flow2[..., 1] = 2.0
    acc.add(gt=gt2, pred=prediction(40.0, np.full((1, 2), 1.35, np.float32), flow2, sf, None), fx=100.0)
    s = acc.summary()
    assert s["num_images"] == 2
    assert s["EPE"]["occ"] == pytest.approx((5 + 0 + 2 + 2) / 4)  # 4 flow pixels, all valid
    # abs rel: |5.4-5.4|/5.4, |5.4-2.7|/2.7 = 1, |1.35-5.4|/5.4 = 0.75 -> (0 + 1 + 0.75) / 3
    assert s["depth"]["abs_rel"] == pytest.approx(1.75 / 3, rel=1e-6)
    assert s["depth"]["sq_rel"] == pytest.approx((2.7**2 / 2.7 + 4.05**2 / 5.4) / 3, rel=1e-6)
    assert s["depth"]["rmse"] == pytest.approx(np.sqrt((2.7**2 + 4.05**2) / 3), rel=1e-6)
    assert s["depth"]["pixels"] == 3
    assert s["temporal_consistency"] == {"aepe_m": pytest.approx(1.0), "pixels": 1}
    # D1: pixel 2 of image 1 (err 10 > 3, 50 %) and image 2's valid pixel (err 30): 2 of 3
    assert s["counts"]["occ"]["D1"]["all"] == {"errors": 2, "pixels": 3, "errors_result": 2,
                                                "pixels_result": 3}
    assert s["occ"]["D1"]["all"] == pytest.approx(200 / 3)
    assert s["counts"]["occ"]["Fl"]["all"]["errors"] == 1  # only (3, 4) vs (0, 0): 5 px > 3 and > 5 %


def test_flow_epe_and_depth_error_sums_hand_values():
    gt = np.array([[[3.0, 4.0], [1.0, 1.0]], [[0.0, 0.0], [-6.0, 8.0]]], np.float32)
    est = np.zeros_like(gt)
    valid = np.array([[True, False], [True, True]])
    assert metrics.flow_epe_sums(gt=gt, gt_valid=valid, estimate=est) == (pytest.approx(15.0), 3)
    est[1, 1] = (-6.0, 5.0)
    assert metrics.flow_epe_sums(gt=gt, gt_valid=valid, estimate=est)[0] == pytest.approx(8.0)

    disp = np.array([[10.0, 20.0], [40.0, 1.0]], np.float32)  # fx*b = 20 -> depth 2, 1, 0.5, (20)
    valid = np.array([[True, True], [True, False]])
    pred = np.array([[3.0, 1.0], [0.25, 99.0]], np.float32)  # errors 1, 0, -0.25 (the 99 is not valid GT)
    sums = metrics.depth_error_sums(gt_disparity=disp, gt_valid=valid, pred_depth=pred, fx=40.0, baseline=0.5)
    assert sums["count"] == 3
    assert sums["abs_rel"] == pytest.approx(1 / 2 + 0 + 0.25 / 0.5)
    assert sums["sq_rel"] == pytest.approx(1 / 2 + 0 + 0.0625 / 0.5)
    assert sums["sq"] == pytest.approx(1 + 0 + 0.0625)


# --------------------------------------------------------------------------------------------------
# make-baseline


def _median_fraction(root, ids):
    values = []
    for idx in ids:
        gt = read_gt(root, idx)
        values.append(gt["disp_occ_0"][gt["disp_occ_0_valid"]] / GT_HW[1])
    return float(np.median(np.concatenate(values)))


def test_constant_baseline_is_the_median_gt_disparity(world, tmp_path):
    out = tmp_path / "constant.ckpt"
    argv = ["--kind", "constant", "--out", str(out), "--height", "32", "--width", "96",
            "--kitti-shards", str(world["shards"])]
    assert run_command(make_baseline, argv) == 0
    model = load_checkpoint(out)
    assert float(model.disparity) == pytest.approx(_median_fraction(world["root"], IDS), rel=1e-6)
    extra = loading.load_model(out, torch.device("cpu"))[1].extra
    assert loading.network_hw(extra, height=None, width=None, checkpoint=out) == (32, 96)
    assert extra["config"]["baseline"]["kind"] == "constant"


def test_constant_baseline_error_paths(world, tmp_path):
    from train_fixtures import clip_sample, write_raw_shards

    with pytest.raises(ValueError, match="needs --kitti-shards"):
        run_command(make_baseline, ["--kind", "constant", "--out", str(tmp_path / "a.ckpt"), "--height", "8",
                                    "--width", "8"])
    raw = write_raw_shards(tmp_path / "raw", num_clips=1, num_shards=1)
    with pytest.raises(ValueError, match=r"has no disp_occ_0\.png \(not a KITTI 2015 set\?\)"):
        run_command(make_baseline, ["--kind", "constant", "--out", str(tmp_path / "b.ckpt"), "--height", "8",
                                    "--width", "8", "--kitti-shards", str(raw)])

    def no_valid(i):
        sample = clip_sample("kitti2015-000004", 4, kitti_id=4)
        sample["disp_occ_0.png"] = kitti2015.encode_disp_png(np.zeros((32, 96), np.float32),
                                                             np.zeros((32, 96), bool))
        return sample

    empty = tmp_path / "novalid"
    write_shard_set(out_dir=empty, keys=["kitti2015-000004"], make_sample=no_valid, num_shards=1, seed=0,
                    extra={}, progress=False)
    with pytest.raises(ValueError, match="novalid: no valid disp_occ_0 pixels"):
        run_command(make_baseline, ["--kind", "constant", "--out", str(tmp_path / "c.ckpt"), "--height", "8",
                                    "--width", "8", "--kitti-shards", str(empty)])
    assert not any(tmp_path.glob("*.ckpt"))
    with pytest.raises(ValueError, match="fraction of the width"):
        build_model("constant", disparity=1.5)


def test_untrained_baseline_is_the_seeded_initial_network(tmp_path):
    paths = {}
    for seed in (3, 4):
        paths[seed] = tmp_path / f"u{seed}.ckpt"
        argv = ["--kind", "untrained", "--out", str(paths[seed]), "--height", "64", "--width", "208",
                "--seed", str(seed)]
        assert run_command(make_baseline, argv) == 0
    torch.manual_seed(3)
    reference = build_model("mmsf").state_dict()
    loaded = load_checkpoint(paths[3]).state_dict()
    assert loaded.keys() == reference.keys() and all(torch.equal(loaded[k], reference[k]) for k in reference)
    other = load_checkpoint(paths[4]).state_dict()
    assert not all(torch.equal(other[k], reference[k]) for k in reference)
    extra = loading.load_model(paths[3], torch.device("cpu"))[1].extra
    assert extra["config"]["val_data"] == {"height": 64, "width": 208}
    assert extra["config"]["baseline"] == {"kind": "untrained", "preset": "mmsf", "seed": 3}


@pytest.mark.parametrize("hw", [(32, 96), (33, 97), (36, 100)])
def test_constant_scales_have_the_network_sizes(hw):
    tiny = dict(encoder_channels=(8, 8, 8, 8, 8), trunk_channels=(8, 8, 8), head_channels=(8, 8),
                max_displacement=1)
    frames = torch.rand(1, 5, 3, *hw)
    k = torch.tensor([[[70.0, 0, hw[1] / 2], [0, 70.0, hw[0] / 2], [0, 0, 1]]])
    with torch.no_grad():
        net = build_model("mmsf", **tiny).eval()(frames, k)
    const = build_model("constant", disparity=0.1)(frames, k)
    for name in ("disparity", "sceneflow_forward", "sceneflow_backward"):
        assert [x.shape for x in getattr(const, name)] == [x.shape for x in getattr(net, name)], name
    assert all(torch.all(d == torch.tensor(0.1)) for d in const.disparity)
    assert all(not s.any() for s in const.sceneflow_forward)
