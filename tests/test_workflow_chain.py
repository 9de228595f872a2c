"""The whole pipeline for real on the tiny synthetic world (tests/configs/pipeline_test.yaml): data stages,
self-supervised training and fine-tuning cut to max_steps, evaluation, pictures and export."""

from __future__ import annotations

import json

import pytest
from workflow_helpers import PIPELINE_TEST, job_counts, snakemake

pytestmark = pytest.mark.slow

RUN = "results/test"


def test_default_target_runs_every_stage(tmp_path):
    result = snakemake("--cores", "2", workdir=tmp_path, configfile=PIPELINE_TEST)
    assert result.returncode == 0, result.stdout + result.stderr
    counts = job_counts(result)
    # evaluate: selfsup (all), finetuned (val), both baselines on all and on val
    expected = {"train": 1, "finetune": 1, "make_baseline": 2, "evaluate": 6, "export": 1}
    assert expected.items() <= counts.items(), counts
    # 3 KITTI 2015-style scenes: "all" = ids 0..2, "val" = id 2.
    evaluated = (("selfsup", "all", 3), ("finetune_synthetic", "val", 1), ("baseline_untrained", "all", 3),
                 ("baseline_constant", "all", 3), ("baseline_untrained", "val", 1),
                 ("baseline_constant", "val", 1))
    for model, ids, images in evaluated:
        metrics = json.loads((tmp_path / RUN / "eval" / model / ids / "metrics.json").read_text())
        assert metrics["num_images"] == images, model
        assert metrics["checkpoint"].endswith(f"models/{model}/final.ckpt")
        assert metrics["data"].endswith(f"shards/kitti2015_{ids}")
        assert set(metrics["occ"]) == {"D1", "D2", "Fl", "SF"}
        assert any((tmp_path / RUN / "eval" / model / ids / "pictures").iterdir())
    for model in ("selfsup", "finetune_synthetic"):
        # Resumable runs keep their intermediate checkpoints beside (not as) the rule's output.
        assert (tmp_path / RUN / "models" / model / "final.ckpt").is_file()
        assert (tmp_path / RUN / "models" / model / "checkpoints").is_dir()
    export = tmp_path / RUN / "export" / "finetune_synthetic" / "val"
    assert json.loads((export / "export.json").read_text())["kitti_ids"] == [2]
    assert all((export / sub / "000002_10.png").is_file() for sub in ("disp_0", "disp_1", "flow"))
