"""Scratch folders are swept only when their writer is provably dead *here*: same host, boot and PID
namespace, and no process with its PID. A writer in another PID namespace (a container sharing the
file system) keeps its live scratch folder even though its PID means nothing to us."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from mmsf.data.shards.index import json_bytes, write_shard_set
from mmsf.utils.liveness import holder_is_gone, holder_token, origin

REPO = Path(__file__).resolve().parents[1]

# Run inside a new PID namespace: fork until the next PID is ``target`` (a PID that is free in the
# test's namespace), then that process makes its scratch folder the way a shard writer does, says
# so, and stays alive until stdin closes.
WRITER = """
import os, sys
from pathlib import Path
from mmsf.data.shards.tar_writer import scratch_name
out, target = Path(sys.argv[1]), int(sys.argv[2])
while True:
    pid = os.fork()
    if pid == 0:
        os._exit(0)
    os.waitpid(pid, 0)
    if pid >= target - 1:
        break
pid = os.fork()
if pid == 0:
    scratch = out.parent / scratch_name(out, "tmp")
    scratch.mkdir()
    (scratch / "shard-000000.tar").write_bytes(b"being written")
    print(os.getpid(), scratch.name, flush=True)
    sys.stdin.read()
    os._exit(0)
os.waitpid(pid, 0)
"""


def _free_pid(low: int = 200, high: int = 2000) -> int:
    return next(p for p in range(low, high) if not Path(f"/proc/{p}").exists())


def _in_new_pid_namespace() -> list[str] | None:
    unshare = shutil.which("unshare")
    if unshare is None:
        return None
    cmd = [unshare, "--user", "--map-root-user", "--pid", "--fork", "--mount-proc"]
    probe = subprocess.run([*cmd, "true"], capture_output=True, timeout=30)
    return cmd if probe.returncode == 0 else None


def _samples():
    keys = ["s0", "s1"]
    return keys, lambda i: {"__key__": keys[i], "a.json": json_bytes({"i": i})}


def test_live_scratch_of_a_writer_in_another_pid_namespace_survives_the_sweep(tmp_path):
    cmd = _in_new_pid_namespace()
    if cmd is None:
        pytest.skip("unshare --user --pid is not available here")
    out = tmp_path / "S"
    target = _free_pid()
    writer = subprocess.Popen([*cmd, sys.executable, "-c", WRITER, str(out), str(target)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        pid, name = writer.stdout.readline().split()
        assert int(pid) == target and not Path(f"/proc/{pid}").exists()  # dead, as seen from here
        keys, make = _samples()
        write_shard_set(out_dir=out, keys=keys, make_sample=make, num_shards=1, seed=0, extra={},
                        progress=False)
        assert (tmp_path / name / "shard-000000.tar").read_bytes() == b"being written"
    finally:
        writer.stdin.close()
        writer.wait(timeout=30)


def test_only_a_dead_holder_of_this_origin_is_gone():
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    dead_pid = int(dead.stdout)
    other = "0" * 12 if origin() != "0" * 12 else "1" * 12
    assert holder_is_gone(dead_pid, origin())
    assert not holder_is_gone(dead_pid, other)  # another host / boot / namespace: cannot tell, keep
    assert not holder_is_gone(os.getppid(), origin())  # alive
    assert not holder_is_gone(os.getpid(), origin())  # ourselves
    assert holder_token(dead_pid) == f"{dead_pid}.{origin()}"


def test_a_dead_pid_of_another_origin_or_an_old_bare_pid_is_left_alone(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    dead_pid = int(dead.stdout)
    other = "0" * 12 if origin() != "0" * 12 else "1" * 12
    kept = [tmp_path / f".S.tmp-{dead_pid}.{other}", tmp_path / f".S.tmp-{dead_pid}"]
    gone = tmp_path / f".S.tmp-{holder_token(dead_pid)}"
    for folder in (*kept, gone):
        folder.mkdir()
    keys, make = _samples()
    write_shard_set(out_dir=tmp_path / "S", keys=keys, make_sample=make, num_shards=1, seed=0, extra={},
                    progress=False)
    assert all(p.is_dir() for p in kept) and not gone.exists()
