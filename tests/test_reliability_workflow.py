"""A user's --configfile is complete on its own: a missing section is an error naming it (never filled
in from the synthetic defaults), and a KITTI source with a synthetic recipe is refused."""

from __future__ import annotations

import yaml
from workflow_helpers import CONFIGS, PIPELINE_TEST, snakemake, write_config


def test_a_section_missing_from_the_user_config_is_an_error(tmp_path):
    config = yaml.safe_load((CONFIGS / "pipeline_kitti.yaml").read_text())
    del config["train"]
    path = tmp_path / "kitti.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    result = snakemake("-n", "--cores", "1", "--config", f"data_dir={tmp_path / 'kitti'}", workdir=tmp_path,
                       configfile=path)
    output = result.stdout + result.stderr
    assert result.returncode != 0
    assert "'train' is a required property" in output, output
    assert "configs/pipeline.yaml not merged in" in output


def test_a_complete_user_config_runs_alone_and_config_overrides_apply(tmp_path):
    config = write_config(tmp_path / "test.yaml", PIPELINE_TEST, run_name="mine")
    result = snakemake("-n", "--cores", "1", "--config", "results_dir=elsewhere", workdir=tmp_path,
                       configfile=config)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "elsewhere/mine/" in result.stdout and "results/synthetic" not in result.stdout


def test_kitti_source_with_a_synthetic_recipe_is_refused(tmp_path):
    config = write_config(tmp_path / "kitti.yaml", "pipeline_kitti.yaml",
                          train={"experiment": "configs/experiments/synthetic_selfsup.yaml"})
    result = snakemake("-n", "--cores", "1", "--config", f"data_dir={tmp_path / 'kitti'}", workdir=tmp_path,
                       configfile=config)
    output = result.stdout + result.stderr
    assert result.returncode != 0
    assert ("data.source is kitti, but these experiments are recipes for the synthetic world: "
            "train.experiment: configs/experiments/synthetic_selfsup.yaml") in output, output


def test_duplicate_key_in_the_pipeline_config_is_an_error(tmp_path):
    text = (PIPELINE_TEST).read_text()
    text = text.replace("run_name: test\n", "run_name: test\nrun_name: x\n")
    path = tmp_path / "dup.yaml"
    path.write_text(text)
    result = snakemake("-n", "--cores", "1", workdir=tmp_path, configfile=path)
    output = result.stdout + result.stderr
    assert result.returncode != 0
    assert "dup.yaml:4: duplicate key 'run_name' (first on line 3)" in output, output
