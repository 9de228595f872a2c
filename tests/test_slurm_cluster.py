"""The SLURM profile on a real one-node cluster (scripts/slurm_local.sh): the tiny pipeline through
workflow/profiles/slurm gives the local run's metrics, every stage runs as a SLURM job, a job over its
memory is named, a missing partition is named, and a 2-rank training job killed with scancel resumes
from its checkpoint on the retry.

Needs root and SLURM (the script installs slurm-wlm and munge with apt-get when they are missing).
Elsewhere the module is skipped with the reason, except on CI (CI=true), where that is a failure.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from workflow_helpers import REPO, job_counts, snakemake

pytestmark = pytest.mark.slow

# The tiny pipeline every workflow test runs (one place to change when it moves).
TEST_CONFIG = REPO / "tests" / "configs" / "pipeline_test.yaml"
SCRIPT = REPO / "scripts" / "slurm_local.sh"
PROFILE = REPO / "workflow" / "profiles" / "slurm"
RUN = "results/test"
# The local cluster keeps no accounting database: job states come from squeue (see the script).
CLUSTER_FLAGS = ("--slurm-status-command", "squeue", "--slurm-init-seconds-before-status-checks", "2")
# What a self-supervised run folder holds (a single-process run also draws learning_curve.png when its
# experiment asks for a learning curve).
RUN_FOLDER = {"checkpoints", "config.yaml", "final.ckpt", "ranks", "run.json", "tensorboard",
              "train_log.jsonl"}


def _unavailable() -> str | None:
    """Why no local cluster can be had here, or None."""
    if not sys.platform.startswith("linux"):
        return f"SLURM local cluster needs Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return "SLURM local cluster needs root (slurmd starts the jobs' processes)"
    if shutil.which("slurmctld") is None and shutil.which("apt-get") is None:
        return "SLURM is not installed and there is no apt-get to install slurm-wlm"
    return None


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    reason = _unavailable()
    if reason:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true but {reason}")
        pytest.skip(reason)
    state = tmp_path_factory.mktemp("slurm-local")
    env = dict(os.environ, MMSF_SLURM_LOCAL_DIR=str(state), MMSF_SLURM_LOCAL_TIMEOUT="120")
    started = subprocess.run(["bash", str(SCRIPT), "start"], env=env, capture_output=True, text=True,
                             timeout=900, check=False)
    try:
        assert started.returncode == 0, started.stdout + started.stderr
        conf = state / "slurm.conf"
        sinfo = subprocess.run(["sinfo", "--noheader", "--format=%c %m %T %P"],
                               env={**env, "SLURM_CONF": str(conf)}, capture_output=True, text=True,
                               check=True).stdout.split()
        yield {"state": state, "conf": conf, "cpus": int(sinfo[0]), "partition": sinfo[3].rstrip("*")}
    finally:
        stopped = subprocess.run(["bash", str(SCRIPT), "stop"], env=env, capture_output=True, text=True,
                                 timeout=120, check=False)
        assert stopped.returncode == 0, stopped.stdout + stopped.stderr
        assert not Path("/etc/slurm/slurm.conf").exists() or state.as_posix() not in Path(
            "/etc/slurm/slurm.conf").read_text()


def _slurm_env(cluster, **extra) -> dict[str, str]:
    return {"SLURM_CONF": str(cluster["conf"]), "MMSF_SLURM_ACCOUNT": "none",
            "MMSF_SLURM_PARTITION": cluster["partition"], **extra}


def _profile_run(cluster, workdir: Path, *args: str, configfile: Path = TEST_CONFIG, timeout=1500, **env):
    """snakemake --profile workflow/profiles/slurm on the local cluster (CPUs of its one node)."""
    old = dict(os.environ)
    os.environ.update(_slurm_env(cluster, **env))
    try:
        return snakemake("--profile", str(PROFILE), "--cores", str(cluster["cpus"]), *CLUSTER_FLAGS, *args,
                         workdir=workdir, configfile=configfile, timeout=timeout)
    finally:
        os.environ.clear()
        os.environ.update(old)


def _client_env(cluster) -> dict[str, str]:
    return {**os.environ, "SLURM_CONF": str(cluster["conf"])}


def _squeue(cluster, *args: str) -> list[str]:
    result = subprocess.run(["squeue", "--noheader", *args], env=_client_env(cluster), capture_output=True,
                            text=True, check=True)
    return result.stdout.splitlines()


def _metrics(root: Path) -> dict[str, dict]:
    """Every evaluation's metrics.json, without what names the working folder or measures time (and the
    checkpoint file's hash: the file also records the code version; its weights are compared apart)."""
    found = {}
    for path in sorted((root / RUN / "eval").glob("*/*/metrics.json")):
        metrics = json.loads(path.read_text())
        for key in ("checkpoint", "checkpoint_sha256", "data", "runtime"):
            metrics.pop(key)
        (metrics.get("motion") or {}).pop("seconds_per_image", None)  # a time, like runtime
        found[str(path.relative_to(root))] = metrics
    return found


@pytest.fixture(scope="module")
def runs(cluster, tmp_path_factory):
    """The tiny pipeline locally and through the SLURM profile, at the same time (the SLURM run mostly
    waits for the plugin's status polls); the wall times go to the test's output."""
    local, remote = tmp_path_factory.mktemp("local"), tmp_path_factory.mktemp("slurm")
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    start = time.monotonic()
    local_run = subprocess.Popen(
        [str(Path(sys.executable).with_name("snakemake")), "--snakefile", str(REPO / "Snakefile"),
         "--directory", str(local), "--configfile", str(TEST_CONFIG), "--cores", str(cluster["cpus"])],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        result = _profile_run(cluster, remote)
        slurm_s = time.monotonic() - start
        local_output, _ = local_run.communicate(timeout=1500)
        local_s = time.monotonic() - start
    finally:
        if local_run.poll() is None:
            local_run.kill()
            local_run.wait()
    assert local_run.returncode == 0, local_output[-5000:]
    assert result.returncode == 0, result.stdout[-5000:] + result.stderr[-20000:]
    print(f"tiny pipeline, both at once: SLURM profile {slurm_s:.0f} s, both done after {local_s:.0f} s")
    return {"local": local, "slurm": remote, "slurm_result": result}


def test_profile_run_equals_local_run(runs, cluster):
    local, remote = _metrics(runs["local"]), _metrics(runs["slurm"])
    assert len(local) == 6 and local.keys() == remote.keys()
    for name, metrics in local.items():
        # same seeds and thread counts: the same trained weights and the same numbers
        assert remote[name] == metrics, name
    import torch

    from mmsf.models import read_checkpoint

    for model in ("baseline_untrained", "baseline_constant", "selfsup", "finetune_synthetic"):
        weights = [read_checkpoint(root / RUN / "models" / model / "final.ckpt")["state_dict"]
                   for root in (runs["local"], runs["slurm"])]
        assert weights[0].keys() == weights[1].keys()
        assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0]), model
    output = runs["slurm_result"].stdout + runs["slurm_result"].stderr
    counts = job_counts(runs["slurm_result"])
    assert {"train": 1, "finetune": 1, "evaluate": 6, "shard": 3, "download": 4}.items() <= counts.items()
    # Every stage ran inside a SLURM job: the small ones in three group jobs, train and finetune alone.
    submitted = [line for line in output.splitlines() if "has been submitted with SLURM jobid" in line]
    logs = {p.parent.relative_to(runs["slurm"] / ".snakemake" / "slurm_logs").parts[0]
            for p in (runs["slurm"] / ".snakemake" / "slurm_logs").rglob("*.log")}
    assert logs == {"group_fetch_download_extract_synth", "group_shards_shard_shard_kitti2015_split_validate",
                    "rule_train", "rule_finetune", "group_evaluate_evaluate_export_make_baseline"}, logs
    assert len(submitted) == 5, submitted
    assert {p.name for p in (runs["local"] / RUN / "models" / "selfsup").iterdir()} == RUN_FOLDER | {
        "learning_curve.png"}
    completed = [line.split("|") for line in _squeue(cluster, "--states=all", "--format=%i|%T|%k")]
    assert sum(state == "COMPLETED" for _, state, _ in completed) >= 5, completed


def test_a_missing_partition_is_named_and_nothing_runs(cluster, tmp_path):
    result = _profile_run(cluster, tmp_path, MMSF_SLURM_PARTITION="nosuchpartition")
    output = result.stdout + result.stderr
    assert result.returncode != 0
    assert (f"MMSF_SLURM_PARTITION=nosuchpartition: no such partition on this cluster (sinfo lists: "
            f"{cluster['partition']})") in output, output[-3000:]
    assert not (tmp_path / "results").exists()


def test_a_job_over_its_memory_is_named_and_leaves_no_output(runs, cluster):
    """train with 200 MB (torch alone is more): SLURM kills it; no final.ckpt; the log says why."""
    workdir = runs["slurm"]
    final = workdir / RUN / "models" / "selfsup" / "final.ckpt"
    result = _profile_run(cluster, workdir, "--forcerun", "train", "--until", "train", "--retries", "0",
                          "--set-resources", "train:mem_mb=200")
    output = result.stdout + result.stderr
    assert result.returncode != 0
    # Without an accounting database the plugin reports the state (FAILED) and names the job's SLURM
    # log, where slurmstepd wrote why it killed the step.
    assert "SLURM status is: 'FAILED'" in output, output[-5000:]
    slurm_logs = re.findall(r"(/\S+/slurm_logs/rule_train/\d+\.log)", output)
    assert slurm_logs, output[-5000:]
    assert "exceeded memory limit" in Path(slurm_logs[-1]).read_text()
    assert not final.exists()


def _two_rank_config(tmp_path: Path, steps: int) -> Path:
    """The test pipeline with a self-supervised experiment that logs and checkpoints every step and draws
    no learning curve (so a kill mid-run leaves a checkpoint behind)."""
    experiment = yaml.safe_load((REPO / "configs" / "experiments" / "synthetic_selfsup.yaml").read_text())
    experiment["run"].update(log_interval=1, ckpt_interval=1, eval_every=0, val_interval=0, image_every=0,
                             val_clips=1)
    # The tiny world has one validation clip, so one shard: the final validation of two ranks draws its
    # clip with replacement (a plain loader refuses fewer shards than ranks).
    experiment["val_data"].update(resampled=True, epoch_samples=1)
    exp_path = tmp_path / "selfsup_every_step.yaml"
    exp_path.write_text(yaml.safe_dump(experiment, sort_keys=False))
    config = yaml.safe_load(TEST_CONFIG.read_text())
    config["train"].update(experiment=str(exp_path), threads=2, max_steps=steps)
    path = tmp_path / "pipeline_two_ranks.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def _log(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_two_rank_training_job_resumes_after_scancel(cluster, tmp_path):
    """The data stages and a 2-rank (gloo) training job through the profile; the training job is
    cancelled once it has checkpointed step 2, and the retry continues from the checkpoint."""
    workdir = tmp_path / "work"
    run_dir = workdir / RUN / "models" / "selfsup"
    steps = 8
    config = _two_rank_config(tmp_path, steps)
    env = dict(os.environ, **_slurm_env(cluster),
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    command = [str(Path(sys.executable).with_name("snakemake")), "--snakefile", str(REPO / "Snakefile"),
               "--directory", str(workdir), "--configfile", str(config), "--profile", str(PROFILE),
               "--cores", str(cluster["cpus"]), *CLUSTER_FLAGS, "--until", "train",
               "--set-resources", "train:ranks=2", f"train:slurm_partition={cluster['partition']}"]
    workdir.mkdir()
    log_path = tmp_path / "snakemake.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env, text=True)
    try:
        # Kill the SLURM job once the 2-rank run has checkpointed step 2.
        deadline = time.monotonic() + 1200
        killed = None
        while killed is None:
            assert proc.poll() is None, log_path.read_text()[-5000:]
            assert time.monotonic() < deadline, log_path.read_text()[-5000:]
            records = _log(run_dir / "train_log.jsonl")
            if any(r["event"] == "train" and r["step"] >= 2 for r in records):
                jobs = [line.split("|") for line in _squeue(cluster, "--format=%i|%k|%C|%T")]
                running = [job for job in jobs if job[1] == "rule_train" and job[3] == "RUNNING"]
                assert len(running) == 1, jobs
                assert running[0][2] == "2", running  # the job holds one CPU per rank
                subprocess.run(["scancel", running[0][0]], env=_client_env(cluster), check=True)
                killed = running[0][0]
            time.sleep(1)
        assert proc.wait(timeout=1200) == 0, log_path.read_text()[-5000:]
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=60)
    output = log_path.read_text()
    assert f"SLURM-job '{killed}' failed, SLURM status is: 'CANCELLED'" in output, output[-5000:]
    records = _log(run_dir / "train_log.jsonl")
    starts = [r for r in records if r["event"] in ("start", "resume")]
    assert len(starts) == 2 and all(r["world_size"] == 2 for r in starts), starts
    resumes = [r["step"] for r in records if r["event"] == "resume"]
    # from the last checkpoint before the kill: step 1 or 2 (the kill came once step 2 was logged)
    assert len(resumes) == 1 and 1 <= resumes[0] < steps, records
    from mmsf.models import read_checkpoint

    assert read_checkpoint(run_dir / "final.ckpt")["step"] == steps
    assert {f"rank-{r:03d}.json" for r in (0, 1)} <= {p.name for p in (run_dir / "ranks").iterdir()}
    # the same kind of run folder as the single-process run (which also drew its learning curve)
    assert {p.name for p in run_dir.iterdir()} == RUN_FOLDER
    assert (run_dir / "checkpoints" / "latest.ckpt").is_file()


def test_a_second_cluster_beside_a_running_one_is_refused(cluster, tmp_path):
    """Another state folder's start finds the running daemons (not its own) and touches nothing."""
    env = dict(os.environ, MMSF_SLURM_LOCAL_DIR=str(tmp_path))
    result = subprocess.run(["bash", str(SCRIPT), "start"], env=env, capture_output=True, text=True,
                            timeout=300, check=False)
    assert result.returncode != 0
    assert f"not started by this script for {tmp_path} is running" in result.stderr, result.stderr
    assert not (tmp_path / "slurm.conf").exists()
    assert str(cluster["state"]) in Path("/etc/slurm/slurm.conf").read_text()
    stopped = subprocess.run(["bash", str(SCRIPT), "stop"], env=env, capture_output=True, text=True,
                             timeout=60, check=False)
    assert stopped.returncode == 0 and "stopped 0 daemon(s)" in stopped.stderr
    assert _squeue(cluster) == []  # the running cluster still answers
