"""Pipeline configs that state a base (`base: configs/pipeline.yaml` + their changes): the workflow
merges the base underneath before the schema check; a missing base or a loop is an error naming the
file, and an unknown key in the child is still refused."""

from __future__ import annotations

from workflow_helpers import CONFIGS, snakemake


def dry_run(tmp_path, text: str, *extra: str):
    path = tmp_path / "mine.yaml"
    path.write_text(text)
    result = snakemake("-n", "-p", "--cores", "1", *extra, workdir=tmp_path, configfile=path)
    return result, result.stdout + result.stderr


def test_a_child_config_runs_with_its_base_and_its_changes(tmp_path):
    result, output = dry_run(tmp_path, "base: configs/pipeline.yaml\nrun_name: mine\n"
                                       "data: {synthetic: {drives: 12}}\n", "--config", "results_dir=out")
    assert result.returncode == 0, output
    # the change, the base's values beside it in the same section, --config on top
    assert "--drives 12 --frames 40 --kitti2015 40" in output, output
    assert "out/mine/" in output and "configs/experiments/synthetic_selfsup.yaml" in output


def test_the_long_pipeline_is_the_default_with_its_changes(tmp_path):
    result = snakemake("-n", "-p", "--cores", "1", workdir=tmp_path,
                       configfile=CONFIGS / "pipeline_long.yaml")
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "--drives 14 --frames 40" in output and "results/synthetic_long/" in output
    assert "synthetic_selfsup_long.yaml" in output and "wild_synthetic_long_assumed.yaml" in output


def test_an_unknown_key_in_a_child_config_is_refused(tmp_path):
    result, output = dry_run(tmp_path, "base: configs/pipeline.yaml\ntrain: {epochs: 3}\n")
    assert result.returncode != 0
    assert "epochs" in output and "Additional properties are not allowed" in output, output


def test_a_missing_base_or_a_loop_is_an_error_naming_the_file(tmp_path):
    result, output = dry_run(tmp_path, "base: configs/nowhere.yaml\nrun_name: mine\n")
    assert result.returncode != 0
    assert "mine.yaml: base: " in output and "configs/nowhere.yaml not found" in output, output
    loop = tmp_path / "loop.yaml"
    loop.write_text(f"base: {loop}\n")
    result, output = dry_run(tmp_path, f"base: {loop}\n")
    assert result.returncode != 0
    assert "the base chain loops" in output, output
