"""evaluate --save-predictions writes the estimates it scored to one HDF5 file; kitti-eval --pred F.h5
scores that file exactly as evaluate did, and like the exported PNGs up to their quantisation."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from evalpred_fixtures import IDS, run_command

from mmsf.commands import evaluate, export_kitti, kitti_eval
from mmsf.evaluation import evaluator, export, loading
from mmsf.models.checkpoint import load_checkpoint
from mmsf.utils.io import file_sha256

SPLITS = ("occ", "noc", "occ_result", "noc_result")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from evalpred_fixtures import make_world

    return make_world(tmp_path_factory.mktemp("h5"))


@pytest.fixture(scope="module")
def saved(world):
    out = world["root"] / "eval"
    # fp32: the values are compared with the model's own fp32 outputs bit for bit
    common = ["--checkpoint", str(world["ckpt"]), "--data", str(world["shards5"]), "--device", "cpu",
              "--quiet", "--precision", "fp32"]
    h5 = out / "predictions.h5"
    assert run_command(evaluate, [*common, "--out", str(out / "metrics.json"), "--runtime-repeats", "0",
                                  "--save-predictions", str(h5)]) == 0
    assert run_command(export_kitti, [*common, "--out", str(out / "png")]) == 0
    return {"h5": h5, "metrics": json.loads((out / "metrics.json").read_text()), "png": out / "png"}


def test_layout_attributes_and_values_are_the_models(world, saved):
    model = load_checkpoint(world["ckpt"]).eval()
    batches, _ = loading.kitti_batches(world["shards5"], hw=(32, 96))
    expected = {p.key: p for batch in batches for p in evaluator.predict_batch(model, batch, flip_pp=True)}
    with h5py.File(saved["h5"], "r") as f:
        n = len(IDS)
        assert f["disparity"].shape == (n, 40, 100) and f["depth"].shape == (n, 40, 100)
        assert f["sceneflow"].shape == (n, 40, 100, 3) and f["optical_flow"].shape == (n, 40, 100, 2)
        assert f["disparity"].chunks == (1, 40, 100) and f["disparity"].compression == "gzip"
        assert sorted(f["kitti_id"][:].tolist()) == sorted(IDS)
        assert json.loads(f.attrs["units"])["optical_flow"] == "px"
        assert f.attrs["checkpoint_sha256"] == file_sha256(world["ckpt"])
        assert f.attrs["preset"] == "mmsf" and f.attrs["baseline"] == 0.54 and f.attrs["precision"] == "fp32"
        assert f.attrs["intrinsics"].shape == (n, 3, 3) and f.attrs["intrinsics"][0, 0, 0] == 70.0
        for row, key in enumerate(f["frame_names"].asstr()[:]):
            pred = expected[key]
            assert f["kitti_id"][row] == evaluator.kitti_id(key)
            pairs = (("disparity", pred.disp_0), ("disparity_next", pred.disp_1), ("depth", pred.depth),
                     ("sceneflow", pred.sceneflow), ("optical_flow", pred.flow))
            for name, ref in pairs:
                assert np.array_equal(f[name][row], ref), name  # full precision, bit for bit
    assert saved["metrics"]["predictions"] == str(saved["h5"].resolve())
    assert saved["metrics"]["precision"] == "fp32"


def test_kitti_eval_of_the_h5_equals_evaluate_and_the_pngs_within_quantisation(world, saved, tmp_path):
    h5_json, png_json = tmp_path / "h5.json", tmp_path / "png.json"
    assert run_command(kitti_eval, ["--gt", str(world["gt"]), "--pred", str(saved["h5"]), "--out",
                                    str(h5_json), "--quiet"]) == 0
    assert run_command(kitti_eval, ["--gt", str(world["gt"]), "--pred", str(saved["png"]), "--out",
                                    str(png_json), "--quiet"]) == 0
    from_h5, from_png = json.loads(h5_json.read_text()), json.loads(png_json.read_text())
    for split in SPLITS:
        assert from_h5[split] == saved["metrics"][split], split  # exactly evaluate's numbers
        for metric, regions in from_png[split].items():
            for region, value in regions.items():
                expected = from_h5[split][metric][region]
                assert value == pytest.approx(expected, abs=2.0), (split, metric, region)
    # per pixel, the PNGs hold the same estimates rounded to 1/256 px (disparity) and 1/64 px (flow)
    estimates = export.H5Estimates(saved["h5"])
    try:
        for idx in IDS:
            full = estimates.estimate(idx, shape=(40, 100))
            png = export.read_frame_estimate(saved["png"], idx, shape=(40, 100))
            for name, step in (("disp_0", 256), ("disp_1", 256), ("flow", 64)):
                a, b = getattr(full, name), getattr(png, name)
                inside = np.isfinite(a) & (np.abs(a) < 200) & (a > 1 / 256 if name != "flow" else True)
                inside = inside if name != "flow" else inside.all(axis=-1)
                assert np.abs(a - b)[inside].max() <= 0.5 / step + 1e-6, name
    finally:
        estimates.close()


def test_missing_id_and_foreign_file_are_named(world, saved, tmp_path):
    bare = tmp_path / "x.h5"
    with h5py.File(bare, "w") as f:
        f.attrs["format"] = "something else"
    with pytest.raises(ValueError, match="x.h5: not an mmsf predictions file"):
        export.evaluate_folders(world["gt"], bare, progress=False)
    partial = tmp_path / "partial.h5"
    run_command(evaluate, ["--checkpoint", str(world["ckpt"]), "--data", str(world["shards5"]), "--device",
                           "cpu", "--quiet", "--runtime-repeats", "0", "--max-samples", "1", "--no-flip-pp",
                           "--out", str(tmp_path / "m.json"), "--save-predictions", str(partial)])
    with pytest.raises(FileNotFoundError, match="partial.h5: no prediction for KITTI id"):
        export.evaluate_folders(world["gt"], partial, progress=False)
