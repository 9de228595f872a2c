"""Every loader ends: a shard set that yields no sample at all (empty tars, members without ``key.ext``
names) is an error naming the shards, for the resampled (endless) draw too, which used to spin forever."""

from __future__ import annotations

import io
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
from train_fixtures import empty_shard_set, tiny_selfsup_config, write_raw_shards

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent


def _tar(path: Path, members: dict[str, bytes]) -> Path:
    with tarfile.open(path, "w") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return path


def _draw(urls: list[Path], *, resampled: bool, num_workers: int) -> subprocess.CompletedProcess:
    """One epoch of the loader over ``urls`` in a child process, so that a loader that never ends fails
    this test by its timeout instead of hanging the test run."""
    code = (
        "import sys\n"
        "from mmsf.data.loading.config import LoaderConfig\n"
        "from mmsf.data.loading.loader import make_loader\n"
        f"cfg = LoaderConfig(height=32, width=96, resampled={resampled}, epoch_samples=4,"
        f" num_workers={num_workers})\n"
        "print(sum(1 for _ in make_loader(sys.argv[1:], cfg)))\n"
    )
    return subprocess.run([sys.executable, "-c", code, *map(str, urls)], capture_output=True, text=True,
                          timeout=120, env={"PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PATH": ""})


@pytest.mark.parametrize("num_workers", [0, 1])
def test_resampled_loader_over_tars_without_samples_ends_naming_them(tmp_path, num_workers):
    empty = _tar(tmp_path / "empty.tar", {})
    no_dots = _tar(tmp_path / "nodots.tar", {"README": b"not a sample", "clip/000001": b"x" * 100})
    result = _draw([empty, no_dots], resampled=True, num_workers=num_workers)
    assert result.returncode != 0
    assert f"no sample in 2 shard(s): {empty}, {no_dots}" in result.stderr, result.stderr[-3000:]
    assert "member named key.ext" in result.stderr


def test_finite_loader_over_an_empty_tar_ends_with_no_batch(tmp_path):
    result = _draw([_tar(tmp_path / "empty.tar", {})], resampled=False, num_workers=0)
    assert result.returncode == 0 and result.stdout.strip() == "0", result.stderr[-3000:]


@pytest.mark.parametrize("resampled", [True, False])
def test_train_on_a_shard_set_without_clips_fails_naming_the_shard(tmp_path, resampled):
    shards = write_raw_shards(tmp_path / "train", num_clips=1, num_shards=1)
    empty_shard_set(shards)  # readable tars without a single clip, recorded so in index.json
    config = tiny_selfsup_config(tmp_path / "exp.yaml", total_steps=2, milestones=(1,), val_interval=0)
    if resampled:
        text = config.read_text()
        assert "resampled: true" in text  # the shipped recipe draws with replacement
    else:
        config.write_text(config.read_text().replace("resampled: true", "resampled: false"))
    code = (f"import sys; sys.path.insert(0, {str(TESTS)!r}); from train_fixtures import run_command\n"
            "raise SystemExit(run_command('train', sys.argv[1:]))\n")
    argv = ["--config", str(config), "--out", str(tmp_path / "run"), "--train-shards", str(shards),
            "--device", "cpu", "--threads", "1"]
    result = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=300,
                            env={"PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PATH": ""})
    assert result.returncode != 0
    assert f"no sample in 1 shard(s): {shards / 'shard-000000.tar'}" in result.stderr, result.stderr[-3000:]
    assert not (tmp_path / "run" / "final.ckpt").exists()
