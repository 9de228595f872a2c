"""`--resume` after the experiment config changed: `--on-config-change error` refuses (naming the keys),
`restart` moves the whole old run to OUT/stale/<UTC time>-step<N>/ (renamed, intact) and starts at step 0,
an unchanged config still resumes; under two gloo ranks both take rank 0's decision."""

from __future__ import annotations

import logging
import re
import shutil
import socket
from pathlib import Path

import pytest
import torch
import yaml
from train_fixtures import read_log, run_command, tiny_selfsup_config, write_raw_shards

from mmsf.models import load_checkpoint, read_checkpoint
from mmsf.training import fit, run_checkpoints
from mmsf.training.distributed import DistInfo

torch.set_num_threads(1)
STAMP = re.compile(r"\d{8}T\d{6}Z-step2")


def _args(config: Path, out: Path, data: dict, *extra: str) -> list[str]:
    return [
        "--config", str(config), "--out", str(out), "--train-shards", str(data["train"]),
        "--val-shards", str(data["val"]), "--device", "cpu", *extra,
    ]  # fmt: skip


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict:
    """A run of config A stopped after 2 of 4 steps (latest + best + final at step 2), and config B (A with
    a longer schedule)."""
    root = tmp_path_factory.mktemp("config_change")
    data = {
        "train": write_raw_shards(root / "train", num_clips=4, num_shards=2),
        "val": write_raw_shards(root / "val", num_clips=2, num_shards=1, offset=50),
        "a": tiny_selfsup_config(root / "a.yaml", total_steps=4, ckpt_interval=2, val_interval=0),
        "b": tiny_selfsup_config(root / "b.yaml", total_steps=5, ckpt_interval=2, val_interval=0),
        "run": root / "run",
    }
    assert run_command("train", _args(data["a"], data["run"], data, "--max-steps", "2")) == 0
    present = {"final.ckpt", "config.yaml", "run.json", "train_log.jsonl", "tensorboard", "ranks",
               "checkpoints"}
    assert {p.name for p in data["run"].iterdir()} == present
    assert (data["run"] / "checkpoints" / run_checkpoints.BEST).exists()
    return data


def _copy(data: dict, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(data["run"], out)
    return out


def test_error_refuses_and_names_the_key(data, tmp_path):
    out = _copy(data, tmp_path)
    with pytest.raises(ValueError, match=r"differs from the checkpoint's: schedule\.total_steps: 4 -> 5"):
        run_command("train", _args(data["b"], out, data, "--resume"))  # --on-config-change error by default
    assert _files(out) == _files(data["run"])  # nothing moved, nothing rewritten


def test_restart_moves_the_old_run_and_starts_at_step_0(data, tmp_path, caplog):
    out = _copy(data, tmp_path)
    before = _files(out)
    argv = _args(data["b"], out, data, "--resume", "--on-config-change", "restart", "--max-steps", "1")
    with caplog.at_level(logging.WARNING, logger="mmsf.training.fit"):
        assert run_command("train", argv) == 0

    (stale,) = (out / "stale").iterdir()
    assert STAMP.fullmatch(stale.name), stale.name
    assert _files(stale) == before  # the whole old run, byte for byte
    latest = read_checkpoint(stale / "checkpoints" / run_checkpoints.LATEST)
    assert latest["step"] == 2 and latest["config"]["schedule"]["total_steps"] == 4
    load_checkpoint(stale / "checkpoints" / run_checkpoints.LATEST)  # the model rebuilds from it
    warning = " ".join(r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    assert "schedule.total_steps: 4 -> 5" in warning and str(stale) in warning

    assert yaml.safe_load((out / "config.yaml").read_text())["schedule"]["total_steps"] == 5
    log = read_log(out / "train_log.jsonl")
    assert log[0]["event"] == "start" and log[0]["step"] == 0
    assert not [r for r in log if r["event"] == "resume"]
    assert [r["step"] for r in log if r["event"] == "train"] == [1]
    assert read_checkpoint(out / "checkpoints" / run_checkpoints.LATEST)["step"] == 1
    assert read_checkpoint(out / "final.ckpt")["config"]["schedule"]["total_steps"] == 5


def test_same_config_resumes_and_moves_nothing(data, tmp_path):
    out = _copy(data, tmp_path)
    argv = _args(data["a"], out, data, "--resume", "--on-config-change", "restart", "--max-steps", "3")
    assert run_command("train", argv) == 0
    assert not (out / "stale").exists()
    log = read_log(out / "train_log.jsonl")
    assert [r["step"] for r in log if r["event"] == "resume"] == [2]
    assert [r["step"] for r in log if r["event"] == "train"] == [1, 2, 3]


def test_finetune_shares_the_flag():
    import argparse

    from mmsf.commands import finetune

    parser = argparse.ArgumentParser()
    finetune.add_arguments(parser)
    base = ["--config", "c", "--out", "o", "--init", "i", "--kitti-shards", "k", "--raw-shards", "r"]
    assert parser.parse_args(base).on_config_change == "error"
    assert parser.parse_args([*base, "--on-config-change", "restart"]).on_config_change == "restart"
    with pytest.raises(SystemExit):
        parser.parse_args([*base, "--on-config-change", "delete"])


# --------------------------------------------------------------------------------------------------
# two gloo ranks: only rank 0 reads and moves, both return its decision (and both fail if it fails)


def _rank(rank: int, port: int, out: str, config: dict, results: str) -> None:
    torch.distributed.init_process_group(
        "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2
    )
    info = DistInfo(rank=rank, local_rank=rank, world_size=2, device=torch.device("cpu"))
    try:
        try:
            moved = fit.settle_config_change(Path(out), config=config, info=info, on_config_change="restart")
            outcome = f"moved {moved}"
        except RuntimeError as exc:
            outcome = f"error {exc}"
        Path(results, f"rank-{rank}.txt").write_text(outcome)
    finally:
        torch.distributed.destroy_process_group()


def _two_ranks(out: Path, config: dict, results: Path) -> list[str]:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    results.mkdir()
    torch.multiprocessing.spawn(_rank, args=(port, str(out), config, str(results)), nprocs=2)
    return [(results / f"rank-{r}.txt").read_text() for r in (0, 1)]


def test_two_ranks_take_rank_0s_decision(tmp_path):
    from mmsf.models import build_model

    model = build_model("mmsf", encoder_channels=(8, 16, 24, 32, 48), trunk_channels=(32, 32, 24),
                        head_channels=(16, 8))  # fmt: skip
    optimizer = torch.optim.Adam(model.parameters())
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=[2])
    out = tmp_path / "run"
    run_checkpoints.save_latest(
        out / "checkpoints", model=model, optimizer=optimizer, scheduler=scheduler,
        state=run_checkpoints.TrainingState(step=2), config={"lr": 1.0}, device=torch.device("cpu"),
    )  # fmt: skip
    (out / "config.yaml").write_text("lr: 1.0\n")

    outcomes = _two_ranks(out, {"lr": 2.0}, tmp_path / "changed")
    (stale,) = (out / "stale").iterdir()
    assert outcomes == [f"moved {stale}"] * 2
    assert sorted(_files(stale)) == ["checkpoints/latest.ckpt", "config.yaml"]

    # every checkpoint unreadable: rank 0 fails, and rank 1 fails with its message instead of waiting
    broken = tmp_path / "broken"
    (broken / "checkpoints").mkdir(parents=True)
    (broken / "checkpoints" / run_checkpoints.LATEST).write_bytes(b"not a checkpoint")
    outcomes = _two_ranks(broken, {"lr": 2.0}, tmp_path / "failed")
    assert all(o.startswith("error ") and "refusing to restart from scratch" in o for o in outcomes), outcomes
    assert not (broken / "stale").exists()


def test_workflow_training_rules_restart_on_a_changed_config(tmp_path):
    """The planned train/finetune jobs resume with --on-config-change restart, and the CLIs accept them."""
    import argparse
    import importlib
    import shlex

    from workflow_helpers import CONFIGS, snakemake

    result = snakemake("-n", "-p", "--cores", "1", workdir=tmp_path, configfile=CONFIGS / "pipeline.yaml")
    assert result.returncode == 0, result.stdout + result.stderr
    lines = result.stdout.splitlines()
    commands = [line.split("Shell command: ", 1)[1] for line in lines if "Shell command: " in line]
    for name in ("train", "finetune"):
        found = [c for c in commands if c.startswith(f"python -m mmsf {name} ")]  # train: selfsup + wild runs
        assert found, name
        for command in found:
            words = shlex.split(command.split(" > ", 1)[0])[4:]
            parser = argparse.ArgumentParser()
            importlib.import_module(f"mmsf.commands.{name}").add_arguments(parser)
            args = parser.parse_args(words)
            assert args.resume and args.on_config_change == "restart", command
