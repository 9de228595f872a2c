"""kill -9 during `mmsf train`, then --resume: at most ckpt_interval steps lost, corrupt checkpoints never
loaded, and the resumed run ends with weights bit-identical to an uninterrupted one (CPU, fixed seeds)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from train_fixtures import read_log, run_command, tiny_selfsup_config, write_raw_shards

from mmsf.models import read_checkpoint

TESTS = Path(__file__).resolve().parent
CKPT_INTERVAL = 2
TOTAL = 8

pytestmark = pytest.mark.slow
torch.set_num_threads(1)


def _args(config, out, shards):
    return ["--config", str(config), "--out", str(out), "--train-shards", str(shards), "--device", "cpu"]


def _train_steps(out: Path) -> list[int]:
    if not (out / "train_log.jsonl").exists():
        return []
    steps = []
    for line in (out / "train_log.jsonl").read_text().splitlines():
        if '"event": "train"' in line and line.endswith("}"):
            steps.append(int(line.split('"step": ')[1].split(",")[0].rstrip("}")))
    return steps


def _kill_during_training(config, out, shards) -> None:
    """Start training in a child process that stops right after logging step 5 (after the checkpoints
    of steps 2 and 4, latest + latest.prev) and says so on stdout; then kill -9 it there. The parent
    waits for that line (or for the child's end), not for a deadline."""
    code = (
        f"import sys, threading; sys.path.insert(0, {str(TESTS)!r}); from train_fixtures import run_command\n"
        "from mmsf.training.run_log import RunLogger\n"
        "real = RunLogger.event\n"
        "def event(self, kind, step, **fields):\n"
        "    real(self, kind, step, **fields)\n"
        "    if kind == 'train' and step == 5:\n"
        "        print('paused at step 5', flush=True)\n"
        "        threading.Event().wait()  # until the parent's SIGKILL\n"
        "RunLogger.event = event\n"
        "raise SystemExit(run_command('train', sys.argv[1:]))\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-c", code, *_args(config, out, shards)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        line = proc.stdout.readline()  # blocks until the child pauses, or returns "" when it exits
        assert line == "paused at step 5\n", f"training ended before it could be killed: {line!r}"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL


def _weights(out: Path):
    return read_checkpoint(out / "final.ckpt")["state_dict"]


def test_kill_resume_corrupt(tmp_path):
    shards = write_raw_shards(tmp_path / "train", num_clips=6, num_shards=2)
    config = tiny_selfsup_config(
        tmp_path / "exp.yaml", total_steps=TOTAL, milestones=(3,), ckpt_interval=CKPT_INTERVAL, val_interval=0
    )
    killed = tmp_path / "killed"
    _kill_during_training(config, killed, shards)
    assert not (killed / "final.ckpt").exists()
    last_logged = max(_train_steps(killed))
    saved = read_checkpoint(killed / "checkpoints" / "latest.ckpt")["step"]
    assert (last_logged, saved) == (5, 4)  # at most CKPT_INTERVAL steps lost
    previous = read_checkpoint(killed / "checkpoints" / "latest.prev.ckpt")["step"]
    assert previous == saved - CKPT_INTERVAL

    assert run_command("train", _args(config, tmp_path / "straight", shards)) == 0
    reference = _weights(tmp_path / "straight")

    # a truncated latest is reported and never loaded: the previous checkpoint is used
    damaged = tmp_path / "damaged"
    shutil.copytree(killed, damaged)
    latest = damaged / "checkpoints" / "latest.ckpt"
    latest.write_bytes(latest.read_bytes()[: latest.stat().st_size // 3])
    assert run_command("train", [*_args(config, damaged, shards), "--resume"]) == 0
    assert [r["step"] for r in read_log(damaged / "train_log.jsonl") if r["event"] == "resume"] == [previous]

    # the killed run continues from its latest checkpoint; the log continues without gaps or repeats
    assert run_command("train", [*_args(config, killed, shards), "--resume"]) == 0
    log = read_log(killed / "train_log.jsonl")
    assert [r["step"] for r in log if r["event"] == "resume"] == [saved]
    assert [r["step"] for r in log if r["event"] == "train"] == list(range(1, TOTAL + 1))

    for out in (killed, damaged):
        weights = _weights(out)
        assert all(torch.equal(weights[k], reference[k]) for k in reference), out.name

    # every checkpoint unreadable: a clear failure, never a silent restart from scratch
    broken = tmp_path / "broken"
    shutil.copytree(killed, broken)
    (broken / "final.ckpt").unlink()
    for name in ("latest.ckpt", "latest.prev.ckpt"):
        path = broken / "checkpoints" / name
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF  # one flipped byte in the middle
        path.write_bytes(bytes(data))
    with pytest.raises(RuntimeError, match="refusing to restart from scratch"):
        run_command("train", [*_args(config, broken, shards), "--resume"])
