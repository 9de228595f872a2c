"""Training in the wild in the workflow: synth_wsvd (random cameras) -> curate_wsvd -> train_wild (the
in-the-wild run and the assumed-camera reference, both --init from the self-supervised model) and
evaluate_wild on held-out videos with ground truth, for real on a tiny synthetic set."""

from __future__ import annotations

import json

import pytest
import torch
from workflow_helpers import PIPELINE_TEST, job_counts, snakemake, write_config

from mmsf.models.checkpoint import read_checkpoint

WSVD = {"enabled": True, "source": "synthetic", "path": None, "clips": None,
        "config": "configs/curation/wsvd_synthetic.yaml", "shards": 1, "seed": 0, "jobs": 1,
        "synthetic": {"seed": 0, "frames": 20, "height": 64, "width": 96, "clean": 2,
                      "calibration": "random"}}
WILD = {"enabled": True, "experiment": "configs/experiments/wild_synthetic.yaml",
        "reference_experiment": "configs/experiments/wild_synthetic_assumed.yaml",
        "test": {"source": "synthetic", "path": None, "synthetic": {"seed": 1, "videos": 1}}}


def _commands(result) -> list[str]:
    lines = result.stdout.splitlines()
    return [line.split("Shell command: ", 1)[1] for line in lines if "Shell command: " in line]


def test_wild_stage_dry_run_commands(tmp_path):
    config = write_config(tmp_path / "wild.yaml", PIPELINE_TEST, wsvd=WSVD, wild=WILD)
    result = snakemake("-n", "-p", "--cores", "1", workdir=tmp_path, configfile=config)
    assert result.returncode == 0, result.stdout + result.stderr
    counts = job_counts(result)
    assert counts["train_wild"] == 2 and counts["evaluate_wild"] == 1 and counts["synth_wsvd_test"] == 1
    commands = _commands(result)
    (wild,) = [c for c in commands if "train --config" in c and "wild_synthetic.yaml" in c]
    assert "--init results/test/models/selfsup/final.ckpt" in wild
    assert "--train-shards results/test/shards/wsvd" in wild
    assert "--out results/test/models/wild" in wild and "--val-shards" not in wild
    (evaluate,) = [c for c in commands if "evaluate-wild" in c]
    for name in ("wild", "wild_assumed"):
        assert f"--checkpoint {name}=results/test/models/{name}/final.ckpt" in evaluate
    assert "--checkpoint before=results/test/models/selfsup/final.ckpt" in evaluate
    assert "--infer-camera before" in evaluate
    assert "--gt results/test/synth/wsvd_test/gt" in evaluate and "--height 64 --width 96" in evaluate
    (synth,) = [c for c in commands if "synth-wsvd" in c and "wsvd_test" not in c]
    assert "--calibration random" in synth and "--clean 2" in synth


def test_wild_seeds_train_replicas_and_evaluate_them_as_runs_of_one_model(tmp_path):
    config = write_config(tmp_path / "wild.yaml", PIPELINE_TEST, wsvd=WSVD, wild={**WILD, "seeds": 2})
    result = snakemake("-n", "-p", "--cores", "1", workdir=tmp_path, configfile=config)
    assert result.returncode == 0, result.stdout + result.stderr
    assert job_counts(result)["train_wild"] == 4
    commands = _commands(result)
    trains = {c.split("--out ")[1].split()[0]: c for c in commands if "train --config" in c and "wild" in c}
    for name in ("wild", "wild_assumed"):
        assert "--seed-offset 0" in trains[f"results/test/models/{name}"]
        assert "--seed-offset 1" in trains[f"results/test/models/{name}_seed2"]
    (evaluate,) = [c for c in commands if "evaluate-wild" in c]
    for name in ("wild", "wild_assumed"):
        assert f"--checkpoint {name}@1=results/test/models/{name}/final.ckpt" in evaluate
        assert f"--checkpoint {name}@2=results/test/models/{name}_seed2/final.ckpt" in evaluate
    assert "--checkpoint before=results/test/models/selfsup/final.ckpt" in evaluate


def test_wild_needs_the_curated_videos(tmp_path):
    config = write_config(tmp_path / "bad.yaml", PIPELINE_TEST, wsvd={**WSVD, "enabled": False},
                          wild=WILD)
    result = snakemake("-n", "--cores", "1", workdir=tmp_path, configfile=config)
    assert result.returncode != 0
    assert "wild.enabled needs the curated stereo videos" in result.stdout + result.stderr


@pytest.mark.slow
def test_wild_rules_run_for_real(tmp_path):
    config = write_config(tmp_path / "wild.yaml", PIPELINE_TEST, wsvd=WSVD, wild=WILD)
    target = "results/test/eval/wild/metrics.json"
    result = snakemake("--cores", "2", target, workdir=tmp_path, configfile=config, timeout=1200)
    assert result.returncode == 0, result.stdout + result.stderr
    counts = job_counts(result)
    assert counts["train_wild"] == 2 and counts["evaluate_wild"] == 1 and counts["train"] == 1
    run = tmp_path / "results" / "test"
    metrics = json.loads((run / "eval" / "wild" / "metrics.json").read_text())
    assert set(metrics["models"]) == {"wild", "wild_assumed", "before"}
    assert metrics["models"]["wild"]["up_to_scale"] and not metrics["models"]["wild_assumed"]["up_to_scale"]
    (video,) = metrics["videos"].values()
    assert 0.625 * 96 <= video["focal_px"] <= 1.875 * 96 and 0.15 <= video["baseline_m"] <= 0.30
    for model in metrics["models"].values():
        assert model["depth_pixels"] > 0 and model["flow_pixels"] > 0 and 0 <= model["Fl"] <= 100
    log_lines = (run / "models" / "wild" / "train_log.jsonl").read_text().splitlines()
    wild_log = [json.loads(line) for line in log_lines]
    assert any("fit_a" in entry for entry in wild_log)  # the disparity scale fit ran in training
    affine = read_checkpoint(run / "models" / "wild" / "final.ckpt")["state_dict"]["disparity_logit_affine"]
    assert affine.shape == (4, 2) and not torch.equal(affine[:, 0], torch.ones(4))  # calibrated at --init
    again = snakemake("--cores", "1", target, workdir=tmp_path, configfile=config)
    assert "Nothing to be done" in again.stdout + again.stderr
