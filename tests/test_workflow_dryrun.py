"""The Snakemake workflow: lint, dry runs of every pipeline config, schema errors, launchers, profiles."""

from __future__ import annotations

import re

import pytest
from workflow_helpers import CONFIGS, PIPELINE_TEST, REPO, job_counts, snakemake, write_config

PIPELINE_CONFIGS = [*(CONFIGS / f"{name}.yaml" for name in ("pipeline", "pipeline_long", "pipeline_kitti")),
                    PIPELINE_TEST]


def shell_commands(stdout: str) -> list[str]:
    return [line.split("Shell command: ", 1)[1] for line in stdout.splitlines() if "Shell command: " in line]


@pytest.mark.parametrize("config", PIPELINE_CONFIGS, ids=lambda path: path.name)
def test_lint_is_clean(tmp_path, config):
    result = snakemake("--lint", workdir=tmp_path, configfile=config)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Lints for" not in result.stdout + result.stderr


def test_default_dry_run_plans_the_whole_synthetic_pipeline(tmp_path):
    result = snakemake("-n", "-p", "--cores", "2", workdir=tmp_path, configfile=CONFIGS / "pipeline.yaml")
    assert result.returncode == 0, result.stdout + result.stderr
    assert job_counts(result) == {
        # download / extract: the raw set + one job per KITTI 2015 archive
        "synth": 1, "download": 4, "extract": 4, "split": 1, "validate": 1,
        "shard": 3,  # train, val (self-supervised), all = val + train (raw clips of fine-tuning)
        "shard_kitti2015": 3,  # all (self-supervised eval, baselines), train + val (fine-tuning)
        "train": 1, "finetune": 1, "make_baseline": 2, "export": 1, "all": 1,
        "synth_wsvd": 1, "curate_wsvd": 1,  # the WSVD curation on the synthetic stereo videos
        # training in the wild: 3 runs (wild.seeds) of the in-the-wild model and of its assumed-camera
        # reference, held-out test videos
        "train_wild": 6, "synth_wsvd_test": 1, "evaluate_wild": 1,
        "evaluate": 6,  # selfsup (all ids), finetuned (val ids), both baselines on all and on val
    }
    commands = shell_commands(result.stdout)
    download = [c for c in commands if c.startswith("python -m mmsf download")]
    # Synthetic archives are "downloaded" from the synth folder by absolute file:// URL.
    synth_url = (tmp_path / "results" / "synthetic" / "synth").as_uri() + "/"
    assert all(f"--base-url {synth_url} " in c for c in download), download
    assert all(" > results/synthetic/logs/" in c and c.endswith(" 2>&1") for c in commands if c != "None")


def test_kitti_dry_run_chains_two_finetune_stages(tmp_path):
    data_dir = tmp_path / "kitti data"
    result = snakemake("-n", "-p", "--cores", "2", "--config", f"data_dir={data_dir}",
                       workdir=tmp_path, configfile=CONFIGS / "pipeline_kitti.yaml")
    assert result.returncode == 0, result.stdout + result.stderr
    counts = job_counts(result)
    assert "synth" not in counts
    assert counts["download"] == 4 and counts["finetune"] == 2 and counts["train"] == 1
    commands = shell_commands(result.stdout)
    downloads = [c for c in commands if " mmsf download " in c]
    assert all("data_manifests/kitti" in c and "--base-url" not in c for c in downloads), downloads
    stage2 = next(c for c in commands if " finetune " in c and "finetune_stage2" in c)
    assert "--init results/kitti/models/finetune_stage1/final.ckpt" in stage2
    assert "--kitti-shards results/kitti/shards/kitti2015_all " in stage2
    assert "--val-shards results/kitti/shards/kitti2015_val " in stage2
    stage1 = next(c for c in commands if " finetune " in c and "finetune_stage1" in c)
    assert "--init results/kitti/models/selfsup/final.ckpt" in stage1
    train = next(c for c in commands if " train --config" in c)
    # gpus: 1 -> plain python (torchrun only for several GPUs); every training job resumes.
    assert train.startswith("python -m mmsf train") and "--resume" in train
    # A data directory with a space stays one shell word.
    assert all(str(data_dir) not in c or f"'{data_dir}" in c for c in commands)


def test_local_archives_become_the_base_url(tmp_path):
    archives = tmp_path / "zips"
    config = write_config(tmp_path / "kitti.yaml", "pipeline_kitti.yaml",
                          data={**_kitti_data(), "kitti": {**_kitti_data()["kitti"],
                                                           "local_archives": str(archives)}})
    result = snakemake("-n", "-p", "--cores", "1", "data", workdir=tmp_path, configfile=config)
    assert result.returncode == 0, result.stdout + result.stderr
    downloads = [c for c in shell_commands(result.stdout) if " mmsf download " in c]
    # (the download stage looks an absolute-URL archive up by name under a base URL: a flat folder)
    assert len(downloads) == 4 and all(f"--base-url {archives.as_uri()}/ " in c for c in downloads)


def _kitti_data() -> dict:
    import yaml

    return yaml.safe_load((CONFIGS / "pipeline_kitti.yaml").read_text())["data"]


@pytest.mark.parametrize("section, key", [("shard", "num_shards"), ("evaluate", "metric")])
def test_unknown_key_is_an_error_naming_it(tmp_path, section, key):
    config = write_config(tmp_path / "bad.yaml", PIPELINE_TEST, **{section: {key: 3}})
    result = snakemake("-n", "--cores", "1", workdir=tmp_path, configfile=config)
    output = result.stdout + result.stderr
    assert result.returncode != 0
    assert re.search(rf"'{key}' was unexpected", output), output


def test_unknown_key_in_a_finetune_stage_is_an_error(tmp_path):
    stage = {"name": "a", "experiment": "x.yaml", "train_ids": "all", "val_ids": None, "epochs": 3}
    config = write_config(tmp_path / "bad.yaml", PIPELINE_TEST, finetune={"stages": [stage]})
    result = snakemake("-n", "--cores", "1", workdir=tmp_path, configfile=config)
    output = result.stdout + result.stderr
    assert result.returncode != 0 and "'epochs' was unexpected" in output, output


def test_duplicate_stage_names_are_an_error(tmp_path):
    stage = {"name": "a", "experiment": "x.yaml", "train_ids": "all", "val_ids": None}
    config = write_config(tmp_path / "bad.yaml", PIPELINE_TEST, finetune={"stages": [stage, stage]})
    result = snakemake("-n", "--cores", "1", workdir=tmp_path, configfile=config)
    output = result.stdout + result.stderr
    assert result.returncode != 0 and "stage names must be unique" in output, output


@pytest.mark.parametrize("gpus, expected", [
    (0, "python -m mmsf train "),
    (4, "torchrun --standalone --nproc-per-node 4 -m mmsf train "),
])
def test_several_gpus_launch_torchrun(tmp_path, gpus, expected):
    config = write_config(tmp_path / "gpu.yaml", PIPELINE_TEST, train={"gpus": gpus})
    result = snakemake("-n", "-p", "--cores", "1", "--resources", "gpu=8", workdir=tmp_path,
                       configfile=config)
    assert result.returncode == 0, result.stdout + result.stderr
    commands = shell_commands(result.stdout)
    assert any(c.startswith(expected) for c in commands), commands
    finetune = next(c for c in commands if " finetune " in c)
    assert finetune.startswith(expected.replace(" train ", " finetune "))


def _resources(stdout: str, rule: str) -> str:
    block = stdout.split(f"rule {rule}:", 1)[1].split("\n\n", 1)[0]
    return re.search(r"resources: (.*)", block).group(1)


def test_slurm_profile_gives_training_a_gpu(tmp_path, monkeypatch):
    monkeypatch.setenv("MMSF_SLURM_PARTITION", "cpu1")
    monkeypatch.setenv("MMSF_SLURM_GPU_PARTITION", "gpu2")
    monkeypatch.setenv("MMSF_SLURM_ACCOUNT", "proj3")
    # no cluster to ask (the profile checks the partitions with sinfo when a controller answers)
    monkeypatch.setenv("SLURM_CONF", str(tmp_path / "no-cluster.conf"))
    config = write_config(tmp_path / "gpu.yaml", PIPELINE_TEST, train={"gpus": 1})
    result = snakemake("-n", "--profile", str(REPO / "workflow" / "profiles" / "slurm"),
                       workdir=tmp_path, configfile=config)
    assert result.returncode == 0, result.stdout + result.stderr
    train = _resources(result.stdout, "train").split(", ")
    assert {"gpu=1", "slurm_partition=gpu2", "slurm_account=proj3", "runtime=4320"} <= set(train), train
    split = _resources(result.stdout, "split").split(", ")
    assert {"slurm_partition=cpu1", "slurm_account=proj3", "runtime=120"} <= set(split), split


def test_local_profile_dry_run(tmp_path):
    result = snakemake("-n", "--profile", str(REPO / "workflow" / "profiles" / "local"),
                       workdir=tmp_path, configfile=PIPELINE_TEST)
    assert result.returncode == 0, result.stdout + result.stderr
    assert job_counts(result)["train"] == 1
