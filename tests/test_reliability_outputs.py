"""No data lost: --out refuses folders the stage did not write, stale scratch folders of killed runs are
removed, and two downloads into one folder cannot leave a corrupt archive under its final name."""

from __future__ import annotations

import hashlib
import io
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mmsf.data.shards.index import INDEX_NAME, json_bytes, write_shard_set
from mmsf.synth.loopback import LoopbackServer
from mmsf.utils.liveness import holder_token

REPO = Path(__file__).resolve().parents[1]


def _samples(n: int = 3):
    keys = [f"s{i}" for i in range(n)]

    def make(i: int) -> dict:
        return {"__key__": keys[i], "a.json": json_bytes({"i": i}), "b.bin": bytes([i]) * 700}

    return keys, make


def _write(out: Path, **kw) -> dict:
    keys, make = _samples()
    return write_shard_set(out_dir=out, keys=keys, make_sample=make, num_shards=2, seed=0, extra={},
                           progress=False, **kw)


def test_out_holding_user_files_is_refused_and_kept(tmp_path):
    out = tmp_path / "U"
    out.mkdir()
    (out / "mine").write_text("x")
    with pytest.raises(FileExistsError, match=r"U: holds 1 file\(s\) that are not part of.*mine"):
        _write(out)
    assert (out / "mine").read_text() == "x"
    # a file in place of the folder, and a foreign index.json, are refused as well
    (tmp_path / "F").write_text("keep")
    with pytest.raises(FileExistsError, match="not a folder"):
        _write(tmp_path / "F")
    assert (tmp_path / "F").read_text() == "keep"
    other = tmp_path / "O"
    other.mkdir()
    (other / INDEX_NAME).write_text('{"format": "something-else"}')
    with pytest.raises(FileExistsError, match="not an index written by mmsf"):
        _write(other)


def test_own_shard_set_empty_folder_and_index_less_set_are_replaced(tmp_path):
    out = tmp_path / "S"
    out.mkdir()  # Snakemake creates the output's folder before the job runs
    first = _write(out)
    assert sorted(p.name for p in out.iterdir()) == [INDEX_NAME, "shard-000000.tar", "shard-000001.tar"]
    assert _write(out) == first  # its own set: replaced
    (out / INDEX_NAME).unlink()  # what Snakemake does to the declared output before a rerun
    assert _write(out) == first


def test_cli_shard_refuses_a_user_folder(tmp_path):
    """The issue's reproduction through the command: `mmsf shard ... --out U` with U/mine."""
    out = tmp_path / "U"
    out.mkdir()
    (out / "mine").write_text("x")
    split = tmp_path / "split.json"
    split.write_text('{"train": [], "val": [], "excluded": [], "frames": {}, "root": "."}')
    result = subprocess.run([sys.executable, "-m", "mmsf", "shard", "--split", str(split), "--subset",
                             "train", "--root", str(tmp_path), "--out", str(out), "--no-progress"],
                            capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)},
                            timeout=120)
    assert result.returncode != 0
    assert "refusing to replace it" in result.stderr and "Traceback" not in result.stderr
    assert (out / "mine").read_text() == "x"


def test_stale_scratch_of_a_dead_process_is_removed(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    dead, alive = holder_token(int(dead.stdout)), holder_token(os.getppid())  # pytest's parent: alive
    stale = [tmp_path / f".S.tmp-{dead}", tmp_path / f".S.jpeg-{dead}-abc123", tmp_path / f".S.old-{dead}"]
    for folder in stale:
        folder.mkdir()
        (folder / "shard-000000.tar").write_bytes(b"half")
    busy = tmp_path / f".S.tmp-{alive}"
    busy.mkdir()
    unrelated = tmp_path / f".T.tmp-{dead}"
    unrelated.mkdir()
    _write(tmp_path / "S")
    assert not any(p.exists() for p in stale)
    assert busy.is_dir() and unrelated.is_dir()  # a running writer's, another set's: left alone
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".S.")) == [busy.name]


def _zip(size: int) -> bytes:
    rng = np.random.default_rng(0)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("a/b.bin", rng.integers(0, 256, size, dtype=np.uint8).tobytes())
    return buf.getvalue()


def test_two_downloads_into_one_folder_at_once(tmp_path):
    blob = _zip(3 << 20)
    digest = hashlib.sha256(blob).hexdigest()
    manifest = tmp_path / "archives.tsv"
    manifest.write_text(f"name\turl\tsize\tsha256\nx.zip\tx.zip\t{len(blob)}\t\n")
    out = tmp_path / "dl"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # paced at 6 MB/s: each download takes ~0.5 s, so the two runs overlap
    with LoopbackServer(rate_bytes_per_s=6e6) as server:
        server.add("x.zip", blob)
        cmd = [sys.executable, "-m", "mmsf", "download", "--manifest", str(manifest), "--out", str(out),
               "--base-url", server.base_url, "--no-progress", "--backoff", "0.01"]
        runs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
                for _ in range(2)]
        results = [(p.wait(timeout=120), *p.communicate()) for p in runs]
    for rc, stdout, stderr in results:
        assert rc == 0, stderr
        assert "1 archives ok" in stdout
    assert hashlib.sha256((out / "x.zip").read_bytes()).hexdigest() == digest
    assert (out / "sha256.tsv").read_text() == f"x.zip\t{digest}\n"
    # whichever came second waited for the first and then found the archive verified
    assert sum("waiting for it to finish" in stderr for _, _, stderr in results) <= 1
    fetched = sorted(stdout.split("(")[1].split(",")[0] for _, stdout, _ in results)
    assert fetched == ["0 fetched", "1 fetched"]


def test_lock_is_released_when_the_holder_dies(tmp_path):
    from mmsf.data.acquire.download import folder_lock

    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'a');"
                               "fcntl.flock(f, fcntl.LOCK_EX); print('locked', flush=True); time.sleep(60)",
                               str(tmp_path / ".lock")], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    holder.kill()
    holder.wait()
    with folder_lock(tmp_path):  # would block forever if the lock outlived its holder
        assert (tmp_path / ".lock").read_text().startswith(f"pid {os.getpid()} on ")


def test_shard_kitti2015_and_curate_wsvd_refuse_a_user_folder_too(tmp_path, tmp_path_factory):
    from test_shard_fixtures import make_kitti2015_tree
    from wsvd_fixtures import TEST_CONFIG, synthetic_set

    from mmsf.data.shards.kitti2015 import write_kitti2015_shards
    from mmsf.data.wsvd.curate import curate_wsvd

    out = tmp_path / "U"
    out.mkdir()
    (out / "mine").write_text("x")
    root = make_kitti2015_tree(tmp_path / "kitti", [0])
    with pytest.raises(FileExistsError, match="refusing to replace it"):
        write_kitti2015_shards(root=root, ids="all", kitti_ids=[0], out_dir=out, num_shards=1, progress=False)
    data, _ = synthetic_set(tmp_path_factory)
    with pytest.raises(FileExistsError, match="refusing to replace it"):  # before any video is analysed
        curate_wsvd(out_dir=out, report_path=tmp_path / "report.json", cfg=TEST_CONFIG,
                    videos=data / "videos", progress=False)
    assert not (tmp_path / "report.json").exists()
    assert sorted(p.name for p in out.iterdir()) == ["mine"]
