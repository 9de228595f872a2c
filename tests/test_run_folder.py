"""The run folder of `mmsf train` / `mmsf finetune`: one writer at a time (mmsf.utils.lock), a stale lock
taken over only when its holder is provably dead, and no run written into a folder that is not a run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from train_fixtures import (
    TINY_MODEL,
    run_command,
    tiny_finetune_config,
    tiny_selfsup_config,
    write_raw_shards,
)

from mmsf.utils import lock

REPO = Path(__file__).resolve().parent.parent
torch.set_num_threads(1)

HOLD = ("import sys; from mmsf.utils.lock import folder_lock\n"
        "with folder_lock(sys.argv[1], what='test holder'):\n"
        "    print('locked', flush=True); sys.stdin.read()\n")


def _holder(folder: Path) -> subprocess.Popen:
    """A process holding ``folder``'s lock until its stdin closes (or it is killed)."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.stdout.readline().strip() == "locked"
    return proc


def _take(folder: Path) -> None:
    with lock.folder_lock(folder, what="mmsf train"):
        pass


def _kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stdin.close()
    proc.stdout.close()


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return write_raw_shards(tmp_path_factory.mktemp("shards") / "train", num_clips=2, num_shards=1)


def _train_argv(config: Path, out: Path, shards: Path, *extra: str) -> list[str]:
    return ["--config", str(config), "--out", str(out), "--train-shards", str(shards), "--device", "cpu",
            "--threads", "1", *extra]


def test_a_live_holder_is_named_and_a_killed_one_is_taken_over(tmp_path, caplog):
    holder = _holder(tmp_path)
    try:
        with pytest.raises(lock.FolderLocked, match=rf"{tmp_path}: another mmsf train is writing here \(pid "
                           rf"{holder.pid} on host {os.uname().nodename}"):
            _take(tmp_path)
    finally:
        _kill(holder)  # SIGKILL: the lock file stays behind
    assert json.loads((tmp_path / ".lock").read_text())["pid"] == holder.pid
    with lock.folder_lock(tmp_path, what="mmsf train") as path:
        assert json.loads(path.read_text())["pid"] == os.getpid()
    assert "no longer running" in caplog.text
    assert not (tmp_path / ".lock").exists()  # released at the end of the block
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no temporary left either


@pytest.mark.parametrize("field,value", [("pid_namespace", "pid:[1]"), ("host", "elsewhere"),
                                         ("boot_id", "another-boot")])
def test_a_dead_pid_elsewhere_is_not_trusted(tmp_path, field, value):
    """A PID of another host, boot or PID namespace says nothing about a process here: refused, with how
    to remove the lock, even though no process of that PID runs here."""
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    record = {**lock.identity(), "pid": int(dead.stdout), field: value, "command": "mmsf train", "since": "x"}
    (tmp_path / ".lock").write_text(json.dumps(record))
    with pytest.raises(lock.FolderLocked, match=rf"rm {tmp_path / '.lock'}"):
        _take(tmp_path)
    assert json.loads((tmp_path / ".lock").read_text()) == record  # left as it was


def test_an_unreadable_lock_is_refused(tmp_path):
    (tmp_path / ".lock").write_text("{half a rec")
    with pytest.raises(lock.FolderLocked, match="unreadable lock record"):
        _take(tmp_path)


def test_two_trains_into_one_folder_at_once(tmp_path, shards):
    """Two real `mmsf train` processes started together: one trains, the other fails at once naming the
    folder and the holder, and the winner's run is whole."""
    config = tiny_selfsup_config(tmp_path / "exp.yaml", total_steps=2, milestones=(1,), ckpt_interval=1,
                                 val_interval=0)
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "mmsf", "train", *_train_argv(config, out, shards, "--max-steps", "1")]
    runs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
            for _ in range(2)]
    results = [(p.wait(timeout=600), *p.communicate()) for p in runs]
    codes = sorted(rc for rc, _, _ in results)
    assert codes == [0, 2], [stderr[-2000:] for _, _, stderr in results]
    (loser,) = [stderr for rc, _, stderr in results if rc == 2]
    winner = next(p for p, (rc, _, _) in zip(runs, results, strict=True) if rc == 0)
    assert f"{out}: another mmsf train is writing here (pid {winner.pid} on host" in loser
    (printed,) = [stdout for rc, stdout, _ in results if "final.ckpt" in stdout]
    assert printed.strip() == f"train: {out / 'final.ckpt'}"
    assert (out / "final.ckpt").is_file() and not (out / ".lock").exists()


def test_finetune_into_a_held_folder_fails_at_once(tmp_path):
    from mmsf.models import build_model, save_checkpoint

    init = tmp_path / "init.ckpt"
    save_checkpoint(init, model=build_model("mmsf", **TINY_MODEL))
    out = tmp_path / "run"
    config = tiny_finetune_config(tmp_path / "ft.yaml")
    holder = _holder(out)
    try:
        argv = ["--config", str(config), "--out", str(out), "--init", str(init), "--kitti-shards",
                str(tmp_path / "k"), "--raw-shards", str(tmp_path / "r"), "--device", "cpu", "--threads", "1"]
        with pytest.raises(lock.FolderLocked, match=rf"{out}: another mmsf finetune is writing here \(pid "
                           rf"{holder.pid}"):
            run_command("finetune", argv)
        assert sorted(p.name for p in out.iterdir()) == [".lock"]  # nothing else written
    finally:
        holder.stdin.close()
        holder.wait()
        holder.stdout.close()
    assert not (out / ".lock").exists()  # the holder released it when it ended


@pytest.mark.parametrize("names", [("config.yaml",), ("config.yaml", "notes.txt"), ("data.csv",)])
def test_a_folder_that_is_not_a_run_is_refused(tmp_path, shards, names):
    out = tmp_path / "mine"
    out.mkdir()
    for name in names:
        (out / name).write_text("the user's own file\n")
    config = tiny_selfsup_config(tmp_path / "exp.yaml", total_steps=2, milestones=(1,))
    for extra in ((), ("--resume",)):
        with pytest.raises(ValueError, match=rf"{out}: not an mmsf run folder \(it holds {names[-1]}"):
            run_command("train", _train_argv(config, out, shards, *extra))
    assert sorted(p.name for p in out.iterdir()) == sorted(names)
    assert all((out / name).read_text() == "the user's own file\n" for name in names)
