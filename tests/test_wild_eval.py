"""Ground truth of the synthetic stereo videos of unknown calibration (synth-wsvd --calibration random
--ground-truth) and its evaluation (mmsf evaluate-wild)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mmsf.cli import main
from mmsf.evaluation.wild import load_ground_truth, score_video
from mmsf.synth.stereo_video import (
    RANDOM_BASELINE_M,
    RANDOM_FOCAL_PER_WIDTH,
    drive_scene,
    make_synthetic_wsvd,
    random_camera,
    write_ground_truth,
)


def test_random_cameras_are_deterministic_varied_and_in_range():
    cams = [random_camera(0, i) for i in range(20)]
    assert cams == [random_camera(0, i) for i in range(20)]
    assert cams[:3] != [random_camera(1, i) for i in range(3)]
    for c in cams:
        assert RANDOM_FOCAL_PER_WIDTH[0] <= c.focal_per_width <= RANDOM_FOCAL_PER_WIDTH[1]
        assert RANDOM_BASELINE_M[0] <= c.baseline_m <= RANDOM_BASELINE_M[1]
        assert c.focal_per_width * c.baseline_m >= 0.2
    assert max(c.focal_per_width * c.baseline_m for c in cams) / min(c.focal_per_width * c.baseline_m
                                                                       for c in cams) > 1.8


@pytest.fixture(scope="module")
def scene():
    return drive_scene(seed=0, drive_index=1, frames=9, height=32, width=48, camera=random_camera(0, 1))


def test_ground_truth_step_one_is_the_renderers(tmp_path, scene):
    from mmsf.synth.render import scene_flow_ground_truth

    summary = write_ground_truth(tmp_path / "a.npz", scene, step=1)
    gt = load_ground_truth(tmp_path / "a.npz")
    assert summary["frames"] == 9 and gt["depth"].shape == (8, 32, 48) and gt["flow"].shape == (8, 32, 48, 2)
    assert np.allclose(gt["k"], scene.k) and float(gt["baseline"]) == pytest.approx(scene.baseline)
    ref = scene_flow_ground_truth(scene, 3)
    assert np.array_equal(gt["flow"][3], ref.flow) and np.array_equal(gt["flow_valid"][3], ref.flow_occ)
    valid = gt["depth_valid"][3]
    assert valid.mean() > 0.3
    assert np.allclose(gt["depth"][3][valid] * ref.disp_0[valid], scene.k[0, 0] * scene.baseline, rtol=1e-5)


def test_ground_truth_of_a_frame_step_composes_the_single_steps(tmp_path, scene):
    write_ground_truth(tmp_path / "one.npz", scene, step=1)
    write_ground_truth(tmp_path / "two.npz", scene, step=2)
    one, two = load_ground_truth(tmp_path / "one.npz"), load_ground_truth(tmp_path / "two.npz")
    assert two["frames"].tolist() == [0, 2, 4, 6, 8]
    assert np.array_equal(two["depth"][1], one["depth"][2])  # frame 2 in both
    # flow 0 -> 2 = flow 0 -> 1 followed by flow 1 -> 2 at the moved position (nearest pixel, inside)
    h, w = one["flow"].shape[1:3]
    v, u = np.mgrid[0:h, 0:w]
    f01 = one["flow"][0]
    u1, v1 = np.rint(u + f01[..., 0]).astype(int), np.rint(v + f01[..., 1]).astype(int)
    inside = (u1 >= 0) & (u1 < w) & (v1 >= 0) & (v1 < h) & one["flow_valid"][0] & two["flow_valid"][0]
    inside[inside] &= one["flow_valid"][1][v1[inside], u1[inside]]
    composed = f01[inside] + one["flow"][1][v1[inside], u1[inside]]
    err = np.linalg.norm(composed - two["flow"][0][inside], axis=-1)
    assert inside.sum() > 100 and np.median(err) < 0.5


def _gt_for_scoring(seed=0):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(5, 50, size=(2, 8, 10)).astype(np.float32)
    flow = rng.normal(0, 4, size=(2, 8, 10, 2)).astype(np.float32)
    valid = np.ones((2, 8, 10), dtype=bool)
    valid[:, 0] = False
    return {"depth": depth, "depth_valid": valid, "flow": flow, "flow_valid": valid.copy()}


def test_scores_are_scale_invariant_for_depth_and_exact_for_flow():
    gt = _gt_for_scoring()
    perfect = [(i, gt["depth"][i] * 3.0, gt["flow"][i]) for i in range(2)]
    s = score_video(gt, perfect)
    assert s["scale"] == pytest.approx(1 / 3.0, rel=1e-6)
    assert s["depth"]["abs_rel"] == pytest.approx(0.0, abs=1e-4) and s["flow"]["outliers"] == 0  # a sum
    assert s["depth"]["a1"] == s["depth"]["count"] == 2 * 7 * 10
    off = [(i, gt["depth"][i] * 3.0, gt["flow"][i] + np.array([10.0, 0.0], np.float32)) for i in range(2)]
    assert score_video(gt, off)["flow"]["outliers"] == 2 * 7 * 10  # every pixel 10 px off
    # a per-frame scale that differs between frames is penalised by the per-video scale, not per frame
    drift = [(0, gt["depth"][0] * 2.0, gt["flow"][0]), (1, gt["depth"][1] * 4.0, gt["flow"][1])]
    s = score_video(gt, drift)
    assert s["depth"]["abs_rel"] > 0.1 and s["depth_frame"]["abs_rel"] == pytest.approx(0.0, abs=1e-4)


def test_evaluate_wild_command_on_a_rendered_video(tmp_path, capsys):
    from mmsf.models import build_model
    from mmsf.models.checkpoint import save_checkpoint

    record = make_synthetic_wsvd(tmp_path / "v", seed=3, frames=9, height=32, width=48, defects=("clean",),
                                 clean_videos=1, layout="videos", calibration="random", ground_truth=True,
                                 gt_step=2, progress=False)
    (video,) = record["videos"].values()
    assert record["ground_truth"] == {"folder": "gt", "step": 2} and video["filter"] is None
    assert 0.625 * 48 <= video["focal_px"] <= 1.875 * 48
    wild = build_model("wild")
    save_checkpoint(tmp_path / "w.ckpt", model=wild)
    save_checkpoint(tmp_path / "m.ckpt", model=build_model("mmsf"))  # named "mmsf" below
    conv = build_model("wild", convention_focal_per_width=0.5)  # the same weights, its own camera
    conv.load_state_dict(wild.state_dict())
    save_checkpoint(tmp_path / "c.ckpt", model=conv)
    out = tmp_path / "metrics.json"
    checkpoints = [f"{name}={tmp_path / f'{name[0]}.ckpt'}" for name in ("wild", "mmsf", "conv")]
    code = main(["evaluate-wild", *[x for c in checkpoints for x in ("--checkpoint", c)], "--videos",
                 str(tmp_path / "v" / "videos"), "--gt", str(tmp_path / "v" / "gt"), "--out", str(out),
                 "--height", "32", "--width", "48", "--threads", "1", "--no-flip-pp",
                 "--infer-camera", "mmsf"])
    assert code == 0
    metrics = json.loads(out.read_text())
    assert metrics["models"]["wild"]["up_to_scale"] and not metrics["models"]["mmsf"]["up_to_scale"]
    assert metrics["models"]["wild"]["camera"] == "convention"
    assert metrics["models"]["mmsf"]["camera"] == "infer"
    assert metrics["models"]["conv"]["convention_focal_per_width"] == 0.5
    assert metrics["models"]["wild"]["convention_focal_per_width"] is None  # 700 px, the shards' camera
    assert metrics["models"]["conv"]["EPE"] != metrics["models"]["wild"]["EPE"]
    assert metrics["videos"]["clean_0"]["windows"] == 1 and metrics["videos"]["clean_0"]["step"] == 2
    for m in metrics["models"].values():
        assert np.isfinite(m["abs_rel"]) and 0 <= m["Fl"] <= 100 and m["depth_pixels"] > 0
    assert "abs_rel" in capsys.readouterr().out
    assert main(["evaluate-wild", "--checkpoint", f"a={tmp_path / 'w.ckpt'}", "--videos", str(tmp_path),
                 "--gt", str(tmp_path / "nothing"), "--out", str(out)]) == 2


def test_the_convention_camera_is_the_models_own():
    from mmsf.evaluation.wild import camera
    from mmsf.models import build_model

    conv = build_model("wild", convention_focal_per_width=0.5)
    assert camera("convention", height=64, width=96, model=conv).tolist() == [
        [48.0, 0.0, 48.0], [0.0, 48.0, 32.0], [0.0, 0.0, 1.0]]
    for model in (None, build_model("wild"), build_model("mmsf")):  # the curated shards' 700 px
        assert camera("convention", height=64, width=96, model=model)[0, 0] == 700.0
    assert camera("infer", height=64, width=96, model=conv)[0, 0] == pytest.approx(0.5809 * 96, abs=0.01)


def test_seed_replicas_are_summarised_per_model(tmp_path, capsys):
    from mmsf.models import build_model
    from mmsf.models.checkpoint import save_checkpoint

    make_synthetic_wsvd(tmp_path / "v", seed=4, frames=9, height=32, width=48, defects=("clean",),
                        clean_videos=1, layout="videos", calibration="random", ground_truth=True, gt_step=2,
                        progress=False)
    for i in (1, 2):
        torch.manual_seed(i)  # two different initialisations: two runs of one model
        save_checkpoint(tmp_path / f"w{i}.ckpt", model=build_model("wild"))
    out = tmp_path / "metrics.json"
    common = ["--videos", str(tmp_path / "v" / "videos"), "--gt", str(tmp_path / "v" / "gt"),
              "--out", str(out), "--height", "32", "--width", "48", "--threads", "1", "--no-flip-pp"]
    code = main(["evaluate-wild", "--checkpoint", f"wild@1={tmp_path / 'w1.ckpt'}", "--checkpoint",
                 f"wild@2={tmp_path / 'w2.ckpt'}", "--checkpoint", f"one={tmp_path / 'w1.ckpt'}",
                 "--infer-camera", "wild", *common])
    assert code == 0
    metrics = json.loads(out.read_text())
    runs = [metrics["models"][n] for n in ("wild@1", "wild@2")]
    assert all(r["camera"] == "infer" for r in runs) and metrics["models"]["one"]["camera"] == "convention"
    summary = metrics["summary"]
    assert summary["wild"]["runs"] == ["wild@1", "wild@2"] and summary["one"]["runs"] == ["one"]
    for c in ("abs_rel", "Fl", "EPE"):
        values = [r[c] for r in runs]
        assert summary["wild"]["mean"][c] == pytest.approx(np.mean(values))
        assert (summary["wild"]["min"][c], summary["wild"]["max"][c]) == (min(values), max(values))
        assert summary["one"]["mean"][c] == metrics["models"]["one"][c]
    assert runs[0]["abs_rel"] != runs[1]["abs_rel"]
    assert "wild (2 runs)" in capsys.readouterr().out
    assert main(["evaluate-wild", "--checkpoint", f"wild@x={tmp_path / 'w1.ckpt'}", *common]) == 2
    assert "NAME@K with an integer K" in capsys.readouterr().err
