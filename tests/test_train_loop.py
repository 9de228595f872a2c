"""`mmsf train` end to end on tiny shards: outputs, logs, schedule, validation/best, resume, init."""

from __future__ import annotations

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from train_fixtures import (
    conv_dtype_spy,
    empty_shard_set,
    read_log,
    run_command,
    tiny_selfsup_config,
    write_raw_shards,
)

from mmsf.config import load_config
from mmsf.models import load_checkpoint, read_checkpoint
from mmsf.training.config import ExperimentConfig
from mmsf.utils.io import read_json
from mmsf.utils.threads import usable_cores

torch.set_num_threads(1)  # the test machines are shared; threads only contend


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("shards")
    return write_raw_shards(root / "train", num_clips=6, num_shards=2), write_raw_shards(
        root / "val", num_clips=2, num_shards=1, offset=50
    )


def _train(config, out, shards, *extra):
    train, val = shards
    args = [
        "--config",
        str(config),
        "--out",
        str(out),
        "--train-shards",
        str(train),
        "--device",
        "cpu",
        *extra,
    ]
    if val is not None:
        args += ["--val-shards", str(val)]
    return run_command("train", args)


def _weights(path):
    return read_checkpoint(path)["state_dict"]


def test_train_writes_every_output(tmp_path, shards):
    config = tiny_selfsup_config(
        tmp_path / "exp.yaml", total_steps=6, milestones=(3,), ckpt_interval=2, val_interval=3
    )
    out = tmp_path / "run"
    assert _train(config, out, shards) == 0
    for name in (
        "final.ckpt",
        "config.yaml",
        "train_log.jsonl",
        "checkpoints/latest.ckpt",
        "checkpoints/latest.prev.ckpt",
        "checkpoints/best.ckpt",
        "ranks/rank-000.json",
    ):
        assert (out / name).is_file(), name
    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    assert {"images/image", "images/disparity", "images/flow"} <= set(events.Tags()["images"])
    assert {"train/total", "train/lr", "train/clips_per_s", "val/total"} <= set(events.Tags()["scalars"])
    assert load_config(out / "config.yaml", ExperimentConfig) == load_config(config, ExperimentConfig)

    log = read_log(out / "train_log.jsonl")
    train = [r for r in log if r["event"] == "train"]
    assert [r["step"] for r in train] == [1, 2, 3, 4, 5, 6]
    # lr of each update: 2e-4 for updates 0..2, halved from update 3 (milestone 3) on
    assert [r["lr"] for r in train] == pytest.approx([2e-4] * 3 + [1e-4] * 3)
    assert all(r["total"] > 0 and "dp" in r and "sf" in r and r["clips_per_s"] > 0 for r in train)
    val = [r for r in log if r["event"] == "val"]
    assert [r["step"] for r in val] == [3, 6]
    best = min(val, key=lambda r: r["total"])
    best_ckpt = read_checkpoint(out / "checkpoints" / "best.ckpt")
    assert best_ckpt["step"] == best["step"] and best_ckpt["val_value"] == pytest.approx(best["total"])

    final = read_checkpoint(out / "final.ckpt")
    assert final["kind"] == "final" and final["step"] == 6 and final["config"]["schedule"]["total_steps"] == 6
    latest = read_checkpoint(out / "checkpoints" / "latest.ckpt")
    assert latest["step"] == 6 and latest["data"][0]["train"]["consumed"] == 2  # 6 clips = 1 epoch of 4 + 2
    for key, value in final["state_dict"].items():
        assert torch.equal(value, latest["state_dict"][key])
    model = load_checkpoint(out / "final.ckpt")
    assert model.spec["overrides"]["trunk_channels"] == [32, 32, 24]
    keys = read_log(out / "ranks" / "rank-000.jsonl")
    assert [r["step"] for r in keys] == [1, 2, 3, 4, 5, 6] and all(len(r["keys"]) == 1 for r in keys)

    with pytest.raises(ValueError, match="pass --resume"):
        _train(config, out, shards)


def test_resumed_run_is_bit_identical_to_an_uninterrupted_one(tmp_path, shards):
    config = tiny_selfsup_config(
        tmp_path / "exp.yaml", total_steps=4, milestones=(2,), ckpt_interval=1, val_interval=0
    )
    assert _train(config, tmp_path / "straight", shards) == 0
    assert _train(config, tmp_path / "pieces", shards, "--max-steps", "3") == 0  # validates at step 3 too
    assert read_checkpoint(tmp_path / "pieces" / "final.ckpt")["step"] == 3
    assert _train(config, tmp_path / "pieces", shards, "--resume") == 0
    straight, pieces = (
        _weights(tmp_path / "straight" / "final.ckpt"),
        _weights(tmp_path / "pieces" / "final.ckpt"),
    )
    assert all(torch.equal(straight[k], pieces[k]) for k in straight)
    log = read_log(tmp_path / "pieces" / "train_log.jsonl")
    assert [r["step"] for r in log if r["event"] == "train"] == [1, 2, 3, 4]
    assert [r["step"] for r in log if r["event"] == "resume"] == [3]
    keys = [r["keys"] for r in read_log(tmp_path / "pieces" / "ranks" / "rank-000.jsonl")]
    assert keys == [r["keys"] for r in read_log(tmp_path / "straight" / "ranks" / "rank-000.jsonl")]
    # the default thread count is the usable cores, whatever else runs on the machine; both runs record it
    # and the resume reused it
    for name in ("straight", "pieces"):
        assert read_json(tmp_path / name / "run.json")["threads"] == usable_cores(), name
    assert {r["threads"] for r in log if r["event"] in ("start", "resume")} == {usable_cores()}


def test_resume_reuses_the_runs_thread_count_and_refuses_another(tmp_path, shards):
    config = tiny_selfsup_config(tmp_path / "exp.yaml", total_steps=2, milestones=(1,), ckpt_interval=1,
                                 val_interval=0)
    out = tmp_path / "run"
    assert _train(config, out, shards[:1] + (None,), "--threads", "1", "--max-steps", "1") == 0
    assert read_json(out / "run.json")["threads"] == 1
    with pytest.raises(ValueError, match=rf"{out / 'run.json'}: this run trains with 1 CPU threads, "
                                         "--threads 2 would make the resumed run differ"):
        _train(config, out, shards[:1] + (None,), "--threads", "2", "--resume")
    with pytest.raises(ValueError, match="pass --resume to continue it"):  # and run.json is left alone
        _train(config, out, shards[:1] + (None,), "--threads", "2")
    assert read_json(out / "run.json")["threads"] == 1
    torch.set_num_threads(2)
    assert _train(config, out, shards[:1] + (None,), "--resume") == 0  # no --threads: the run's own count
    assert torch.get_num_threads() == 1
    log = read_log(out / "train_log.jsonl")
    assert [(r["event"], r["threads"]) for r in log if r["event"] in ("start", "resume")] == [
        ("start", 1), ("resume", 1)]


def test_resume_without_checkpoint_starts_fresh_and_init_is_not_resume(tmp_path, shards):
    config = tiny_selfsup_config(tmp_path / "exp.yaml", total_steps=2, milestones=(1,), ckpt_interval=2)
    assert _train(config, tmp_path / "a", shards[:1] + (None,), "--resume") == 0  # nothing to resume yet
    assert not (tmp_path / "a" / "checkpoints" / "best.ckpt").exists()  # no --val-shards: no best
    init = tmp_path / "a" / "final.ckpt"
    assert _train(config, tmp_path / "b", shards[:1] + (None,), "--init", str(init), "--max-steps", "1") == 0
    log = read_log(tmp_path / "b" / "train_log.jsonl")
    assert log[0]["event"] == "start" and log[0]["step"] == 0
    assert [r["lr"] for r in log if r["event"] == "train"] == [2e-4]  # a fresh schedule


def test_init_from_a_different_architecture_is_an_error(tmp_path, shards):
    from mmsf.models import build_model, save_checkpoint

    other = tmp_path / "other.ckpt"
    save_checkpoint(
        other,
        model=build_model(
            "mmsf", encoder_channels=(8, 16, 24, 32, 64), trunk_channels=(32, 32, 24), head_channels=(16, 8)
        ),
    )
    config = tiny_selfsup_config(tmp_path / "exp.yaml", total_steps=2, milestones=(1,))
    with pytest.raises(ValueError, match="weights do not fit"):
        _train(config, tmp_path / "run", shards, "--init", str(other))


def test_resume_refuses_a_changed_experiment(tmp_path, shards):
    config = tiny_selfsup_config(tmp_path / "exp.yaml", total_steps=3, milestones=(1,), ckpt_interval=1)
    assert _train(config, tmp_path / "run", shards[:1] + (None,), "--max-steps", "1") == 0
    changed = tiny_selfsup_config(tmp_path / "exp2.yaml", total_steps=3, milestones=(2,), ckpt_interval=1)
    with pytest.raises(ValueError, match="schedule.milestones"):
        _train(changed, tmp_path / "run", shards[:1] + (None,), "--resume")
    assert load_config(tmp_path / "run" / "config.yaml", ExperimentConfig) == load_config(
        config, ExperimentConfig
    )


def test_bf16_autocast_and_channels_last_paths(tmp_path, shards, monkeypatch):
    import mmsf.training.self_supervised as loop

    # On by default only with CUDA; forced on here to run the same code path on CPU.
    calls = conv_dtype_spy(monkeypatch, loop)
    runs = {}
    for amp in (True, False):
        config = tiny_selfsup_config(
            tmp_path / f"exp-{amp}.yaml", total_steps=2, milestones=(1,), amp=amp, channels_last=amp,
            val_interval=2,
        )
        calls.clear()
        assert _train(config, tmp_path / f"run-{amp}", shards) == 0
        training = {dtype for is_training, dtype in calls if is_training}
        # every training forward (left pass and the flipped right-view pass) runs in bf16 or none does;
        # validation runs under the same autocast as training
        assert training == ({torch.bfloat16} if amp else {torch.float32}), (amp, calls)
        assert {dtype for is_training, dtype in calls if not is_training} == training  # validation
        runs[amp] = read_log(tmp_path / f"run-{amp}" / "train_log.jsonl")
        assert runs[amp][0]["event"] == "start" and runs[amp][0]["precision"] == ("bf16" if amp else "fp32")
    train = {amp: [r["total"] for r in log if r["event"] == "train"] for amp, log in runs.items()}
    assert all(torch.isfinite(torch.tensor(v)).all() for v in train.values())
    # the same first step (same weights, same clip): bf16 rounding moves the loss, but only a little
    assert train[True][0] != train[False][0]
    assert train[True][0] == pytest.approx(train[False][0], rel=0.05)
    final = read_checkpoint(tmp_path / "run-True" / "final.ckpt")
    assert all(v.dtype == torch.float32 for v in final["state_dict"].values() if v.is_floating_point())
    reference = read_checkpoint(tmp_path / "run-False" / "final.ckpt")["state_dict"]
    assert any(not torch.equal(v, reference[k]) for k, v in final["state_dict"].items())


def test_detach_window_reaches_the_loss(tmp_path, shards, monkeypatch):
    import mmsf.training.self_supervised as loop

    calls = []
    real = loop.selfsup_loss

    def spy(**kwargs):
        calls.append((torch.is_grad_enabled(), kwargs["detach_disparity"]))
        return real(**kwargs)

    monkeypatch.setattr(loop, "selfsup_loss", spy)
    config = tiny_selfsup_config(
        tmp_path / "exp.yaml", total_steps=4, milestones=(2,), detach_steps=2, val_interval=0, ckpt_interval=4
    )
    assert _train(config, tmp_path / "run", shards[:1] + (None,)) == 0
    assert calls == [(True, True), (True, True), (True, False), (True, False)]


@pytest.mark.parametrize("flag,value", [("--max-steps", "0"), ("--threads", "-1")])
def test_bad_run_flags(tmp_path, shards, flag, value):
    config = tiny_selfsup_config(tmp_path / "exp.yaml")
    with pytest.raises(ValueError, match=flag):
        _train(config, tmp_path / "run", shards, flag, value)
    assert not (tmp_path / "run").exists()


@pytest.mark.filterwarnings("ignore:Detected call of `lr_scheduler.step\\(\\)` before")
def test_non_finite_steps_in_a_row_abort_the_run(tmp_path, shards, monkeypatch):
    import mmsf.training.fit as fit
    import mmsf.training.self_supervised as loop

    assert fit.MAX_CONSECUTIVE_SKIPS == 10  # the rule; lowered below only to keep the run short
    monkeypatch.setattr(fit, "MAX_CONSECUTIVE_SKIPS", 3)
    real = loop.selfsup_loss

    def poisoned(**kwargs):
        total, parts = real(**kwargs)
        return total * float("nan"), parts  # every gradient becomes NaN

    monkeypatch.setattr(loop, "selfsup_loss", poisoned)
    config = tiny_selfsup_config(
        tmp_path / "exp.yaml", total_steps=6, milestones=(5,), ckpt_interval=2, val_interval=0
    )
    with pytest.raises(RuntimeError, match="3 consecutive steps with a non-finite loss or gradients"):
        _train(config, tmp_path / "run", shards[:1] + (None,))
    train = [r for r in read_log(tmp_path / "run" / "train_log.jsonl") if r["event"] == "train"]
    assert [r["step"] for r in train] == [1, 2]  # two skips are tolerated, the third is not
    assert all(r["skipped"] == 1.0 for r in train)
    assert not (tmp_path / "run" / "final.ckpt").exists()
    latest = read_checkpoint(tmp_path / "run" / "checkpoints" / "latest.ckpt")
    assert latest["step"] == 2 and latest["optimizer"]["state"] == {}  # no update was ever applied


@pytest.mark.filterwarnings("ignore:Detected call of `lr_scheduler.step\\(\\)` before")
def test_a_short_run_without_a_single_finite_update_fails(tmp_path, shards, monkeypatch):
    import mmsf.training.self_supervised as loop

    real = loop.selfsup_loss
    monkeypatch.setattr(loop, "selfsup_loss", lambda **kwargs: (real(**kwargs)[0] * float("nan"), {}))
    config = tiny_selfsup_config(tmp_path / "exp.yaml", total_steps=2, milestones=(1,), val_interval=0)
    with pytest.raises(RuntimeError, match=r"every update of steps 1\.\.2 had a non-finite loss or "
                                           "gradients, so none was applied"):
        _train(config, tmp_path / "run", shards[:1] + (None,), "--threads", "1")
    assert not (tmp_path / "run" / "final.ckpt").exists()


def test_validation_without_clips_is_an_error(tmp_path, shards):
    empty = write_raw_shards(tmp_path / "empty", num_clips=1, num_shards=1)
    empty_shard_set(empty)  # readable tars without a single clip
    config = tiny_selfsup_config(tmp_path / "exp.yaml", total_steps=2, milestones=(1,), val_interval=1)
    with pytest.raises(RuntimeError, match="validation yielded no clips"):
        _train(config, tmp_path / "run", (shards[0], empty))
