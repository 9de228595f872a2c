"""`mmsf train` under `torchrun --standalone --nproc-per-node 2` on CPU (gloo): replicas stay identical,
each rank reads different clips, validation is reduced over ranks, and a torchrun restart resumes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from train_fixtures import read_log, tiny_selfsup_config, write_raw_shards

from mmsf.models import read_checkpoint

TESTS = Path(__file__).resolve().parent
TORCHRUN = Path(sys.executable).parent / "torchrun"

pytestmark = pytest.mark.slow


def _torchrun(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    script = tmp_path / "entry.py"
    script.write_text(
        f"import sys\nsys.path.insert(0, {str(TESTS)!r})\nfrom train_fixtures import run_command\n"
        "raise SystemExit(run_command('train', sys.argv[1:]))\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [str(TORCHRUN), "--standalone", "--nproc-per-node", "2", str(script), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _single_process_validation(config: Path, checkpoint: Path, val: Path) -> dict[str, float]:
    """The validation of `mmsf train` (mean self-supervised loss per clip) over every clip of ``val``,
    in this process alone."""
    import dataclasses

    import torch

    from mmsf.config import load_config
    from mmsf.data.shards.index import shard_urls
    from mmsf.models import load_checkpoint
    from mmsf.training.config import ExperimentConfig
    from mmsf.training.distributed import DistInfo
    from mmsf.training.fit import resolve_flags
    from mmsf.training.self_supervised import SelfSupStep, mean_over_clips

    cfg = load_config(config, ExperimentConfig)
    model = load_checkpoint(checkpoint).eval()
    info = DistInfo(rank=0, local_rank=0, world_size=1, device=torch.device("cpu"))
    amp, _ = resolve_flags(cfg.run, info.device)  # the arithmetic the run validated in
    step = SelfSupStep(model, loss_config=cfg.loss, amp=amp)
    loader = dataclasses.replace(cfg.val_data, rank=0, world_size=1)

    def clip_sums(batch):
        total, parts, _ = step.selfsup(batch, detach_disparity=False)
        return {name: (float(v), 1) for name, v in {"total": total, **parts}.items()}

    with torch.no_grad():
        return mean_over_clips(shard_urls(val), loader, clip_sums, max_clips=None, info=info)


def test_two_rank_training(tmp_path):
    train = write_raw_shards(tmp_path / "train", num_clips=8, num_shards=4)
    val = write_raw_shards(tmp_path / "val", num_clips=4, num_shards=2, offset=50)
    config = tiny_selfsup_config(
        tmp_path / "exp.yaml", total_steps=3, milestones=(2,), ckpt_interval=2, val_interval=0
    )
    out = tmp_path / "run"
    args = [
        "--config",
        str(config),
        "--out",
        str(out),
        "--train-shards",
        str(train),
        "--val-shards",
        str(val),
        "--device",
        "cpu",
    ]
    result = _torchrun(tmp_path, *args)
    assert result.returncode == 0, result.stderr[-3000:]

    hashes = [json.loads((out / "ranks" / f"rank-{r:03d}.json").read_text()) for r in (0, 1)]
    assert (
        hashes[0]["state_sha256"] == hashes[1]["state_sha256"] and hashes[0]["step"] == hashes[1]["step"] == 3
    )
    keys = [[r["keys"][0] for r in read_log(out / "ranks" / f"rank-{r:03d}.jsonl")] for r in (0, 1)]
    assert len(keys[0]) == len(keys[1]) == 3 and keys[0] != keys[1]
    log = read_log(out / "train_log.jsonl")
    assert log[0]["event"] == "start" and log[0]["world_size"] == 2
    assert [r["step"] for r in log if r["event"] == "train"] == [1, 2, 3]
    val_records = [r for r in log if r["event"] == "val"]
    assert len(val_records) == 1 and val_records[0]["step"] == 3
    # reduced over both ranks' shards: the same numbers as one process validating all 4 clips with the
    # weights of step 3 (validation ran after the last update, so they are final.ckpt's)
    single = _single_process_validation(config, out / "final.ckpt", val)
    assert single.keys() <= val_records[0].keys()
    for name, value in single.items():
        assert val_records[0][name] == pytest.approx(value, rel=1e-5, abs=1e-7), name
    assert read_checkpoint(out / "final.ckpt")["step"] == 3

    # what torchrun does after a failure: all workers start again with --resume and continue from latest
    pieces = tmp_path / "pieces"
    pieces_args = [*args[:3], str(pieces), *args[4:]]
    result = _torchrun(tmp_path, *pieces_args, "--max-steps", "2")
    assert result.returncode == 0, result.stderr[-3000:]
    result = _torchrun(tmp_path, *pieces_args, "--resume")
    assert result.returncode == 0, result.stderr[-3000:]
    assert [r["step"] for r in read_log(pieces / "train_log.jsonl") if r["event"] == "resume"] == [2]
    assert (
        json.loads((pieces / "ranks" / "rank-001.json").read_text())["state_sha256"]
        == hashes[1]["state_sha256"]
    )
    resumed_keys = [
        [r["keys"][0] for r in read_log(pieces / "ranks" / f"rank-{r:03d}.jsonl")] for r in (0, 1)
    ]
    assert resumed_keys == keys  # each rank continued its own data stream
