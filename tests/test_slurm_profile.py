"""workflow/profiles/slurm refuses to start without what it needs, naming it, before any job is planned:
its site variables, sbatch on PATH; a dry run plans the CPU ranks of a multi-rank training job, and the
local-cluster script refuses bad commands. No cluster is needed (tests/test_slurm_cluster.py runs one)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from workflow_helpers import REPO, snakemake, write_config

PROFILE = REPO / "workflow" / "profiles" / "slurm"
# The tiny pipeline every workflow test runs (one place to change when it moves).
TEST_CONFIG = REPO / "tests" / "configs" / "pipeline_test.yaml"


@pytest.fixture
def site(monkeypatch, tmp_path):
    monkeypatch.setenv("MMSF_SLURM_ACCOUNT", "none")
    monkeypatch.setenv("MMSF_SLURM_PARTITION", "default")
    monkeypatch.delenv("MMSF_SLURM_GPU_PARTITION", raising=False)
    # no controller to ask about partitions, whether or not SLURM is installed here
    monkeypatch.setenv("SLURM_CONF", str(tmp_path / "no-cluster.conf"))
    return monkeypatch


@pytest.mark.parametrize("name", ["MMSF_SLURM_ACCOUNT", "MMSF_SLURM_PARTITION"])
def test_an_unset_site_variable_is_named(site, tmp_path, name):
    site.delenv(name)
    result = snakemake("-n", "--profile", str(PROFILE), workdir=tmp_path, configfile=TEST_CONFIG)
    output = result.stdout + result.stderr
    assert result.returncode != 0
    assert f"the environment variable {name} is not set; export {name}=" in output, output[-2000:]
    assert not (tmp_path / "results").exists() and not (tmp_path / ".snakemake").exists()


def test_no_sbatch_on_path_is_named(site, tmp_path):
    # PATH: the venv (snakemake, python) and the few system tools snakemake itself calls, no SLURM.
    tools = tmp_path / "bin"
    tools.mkdir()
    for tool in ("sh", "bash", "which"):
        (tools / tool).symlink_to(shutil.which(tool))
    site.setenv("PATH", f"{Path(sys.executable).parent}{os.pathsep}{tools}")
    result = snakemake("--profile", str(PROFILE), "--cores", "1", workdir=tmp_path / "work",
                       configfile=TEST_CONFIG, timeout=120)
    output = result.stdout + result.stderr
    assert result.returncode != 0
    assert "workflow/profiles/slurm: sbatch is not on PATH" in output, output[-2000:]
    assert not (tmp_path / "work" / "results").exists()


def test_cpu_ranks_split_the_threads_and_get_torchrun(site, tmp_path):
    config = write_config(tmp_path / "two.yaml", TEST_CONFIG, train={"threads": 2})
    result = snakemake("-n", "-p", "--profile", str(PROFILE), "--set-resources", "train:ranks=2",
                       workdir=tmp_path, configfile=config)
    assert result.returncode == 0, result.stdout + result.stderr
    train = next(line for line in result.stdout.splitlines() if " -m mmsf train " in line)
    assert train.startswith("Shell command: torchrun --standalone --nproc-per-node 2 -m mmsf train "), train
    assert " --threads 1 " in train, train


def test_a_gpu_job_runs_one_rank_per_gpu(site, tmp_path):
    config = write_config(tmp_path / "gpu.yaml", TEST_CONFIG, train={"gpus": 2})
    result = snakemake("-n", "-p", "--profile", str(PROFILE), "--set-resources", "train:ranks=3",
                       workdir=tmp_path, configfile=config)
    output = result.stdout + result.stderr
    assert result.returncode != 0
    assert "train.gpus is 2 but the ranks resource is 3" in output, output[-2000:]


def _script(state: Path, command: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(REPO / "scripts" / "slurm_local.sh"), command], capture_output=True,
                          text=True, env={**os.environ, "MMSF_SLURM_LOCAL_DIR": str(state)}, check=False)


def test_local_cluster_script_usage(tmp_path):
    result = _script(tmp_path, "restart")
    assert result.returncode != 0
    assert "usage: scripts/slurm_local.sh start|stop|status|env" in result.stderr


def test_local_cluster_status_of_a_cluster_never_started(tmp_path):
    result = _script(tmp_path, "status")
    assert result.returncode == 3
    assert result.stdout.splitlines() == [f"{d}: not running" for d in ("munged", "slurmctld", "slurmd")]
