"""Training checkpoints: latest/prev rotation, corrupt-file fallback, RNG round trip, config checks."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from mmsf.training import run_checkpoints

TINY_MODEL = dict(encoder_channels=(8, 16, 24, 32, 48), trunk_channels=(32, 32, 24), head_channels=(16, 8))


def _tiny_model():
    from mmsf.models import build_model

    return build_model("mmsf", **TINY_MODEL)


def _parts():
    model = _tiny_model()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=[2], gamma=0.5)
    return model, optimizer, scheduler


def _save(ckpt_dir, model, optimizer, scheduler, step, config=None):
    state = run_checkpoints.TrainingState(
        step=step, best_value=1.5, best_step=step, data=[{"train": {"epoch": 0, "consumed": step}}]
    )
    return run_checkpoints.save_latest(
        ckpt_dir,
        model=model,
        optimizer=optimizer,
        scheduler=scheduler,
        state=state,
        config=config or {"a": 1},
        device=torch.device("cpu"),
    )


def test_rng_round_trip():
    states = run_checkpoints.capture_rng(torch.device("cpu"))
    expected = (random.random(), np.random.rand(), torch.rand(1).item())
    random.random(), np.random.rand(), torch.rand(1)
    run_checkpoints.restore_rng(states, torch.device("cpu"))
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected


def _take_steps(model, optimizer, scheduler, steps):
    """Real Adam updates (moments and step counts become non-trivial) and scheduler steps."""
    for _ in range(steps):
        optimizer.zero_grad()
        sum((p.float() ** 2).sum() for p in model.parameters()).backward()
        optimizer.step()
        scheduler.step()


def _assert_same_optimizer_state(a: dict, b: dict):
    assert a["param_groups"] == b["param_groups"]
    assert a["state"].keys() == b["state"].keys() and len(a["state"]) > 0
    for index, state in a["state"].items():
        assert state.keys() == b["state"][index].keys()
        for name, value in state.items():
            other = b["state"][index][name]
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(other)), (index, name)


def test_latest_rotation_and_restore(tmp_path):
    model, optimizer, scheduler = _parts()
    _take_steps(model, optimizer, scheduler, 2)
    _save(tmp_path, model, optimizer, scheduler, step=3)
    _take_steps(model, optimizer, scheduler, 1)  # past the milestone: lr halved
    assert not (tmp_path / run_checkpoints.LATEST_PREV).exists()
    _save(tmp_path, model, optimizer, scheduler, step=6)
    assert (tmp_path / run_checkpoints.LATEST_PREV).exists()
    path, payload = run_checkpoints.find_resume_checkpoint(tmp_path)
    assert path.name == run_checkpoints.LATEST
    fresh, fresh_opt, fresh_sched = _parts()
    restored = run_checkpoints.restore_training(
        payload,
        path,
        model=fresh,
        optimizer=fresh_opt,
        scheduler=fresh_sched,
        config={"a": 1},
        device=torch.device("cpu"),
    )
    assert restored.step == 6 and restored.best_value == 1.5 and restored.data[0]["train"]["consumed"] == 6
    for a, b in zip(model.state_dict().values(), fresh.state_dict().values()):
        assert torch.equal(a, b)
    # Adam's moments and step counts, and the schedule's position, come back too
    _assert_same_optimizer_state(optimizer.state_dict(), fresh_opt.state_dict())
    assert fresh_sched.state_dict() == scheduler.state_dict() and fresh_sched.last_epoch == 3
    assert fresh_opt.param_groups[0]["lr"] == pytest.approx(5e-4)
    # and they continue identically: one more update from each gives the same weights
    _take_steps(model, optimizer, scheduler, 1)
    _take_steps(fresh, fresh_opt, fresh_sched, 1)
    for a, b in zip(model.state_dict().values(), fresh.state_dict().values()):
        assert torch.equal(a, b)
    assert "code_version" in run_checkpoints.checkpoint_extra(payload, path)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_corrupt_latest_falls_back_to_prev(tmp_path, damage, caplog):
    model, optimizer, scheduler = _parts()
    _save(tmp_path, model, optimizer, scheduler, step=3)
    _save(tmp_path, model, optimizer, scheduler, step=6)
    latest = tmp_path / run_checkpoints.LATEST
    data = latest.read_bytes()
    latest.write_bytes({"truncate": data[: len(data) // 2], "garbage": b"x" * 1000, "empty": b""}[damage])
    path, payload = run_checkpoints.find_resume_checkpoint(tmp_path)
    assert path.name == run_checkpoints.LATEST_PREV
    assert run_checkpoints.checkpoint_extra(payload, path)["step"] == 3
    assert "cannot resume" in caplog.text


def test_all_corrupt_fails_clearly(tmp_path):
    (tmp_path / run_checkpoints.LATEST).write_bytes(b"not a checkpoint")
    with pytest.raises(RuntimeError, match="refusing to restart from scratch"):
        run_checkpoints.find_resume_checkpoint(tmp_path)


def test_no_checkpoint_means_fresh_start(tmp_path):
    assert run_checkpoints.find_resume_checkpoint(tmp_path) is None


def test_weights_only_checkpoint_is_not_resumable(tmp_path):
    model = _tiny_model()
    run_checkpoints.save_weights(tmp_path / run_checkpoints.LATEST, model=model, kind="final", step=5,
                                 config={})
    with pytest.raises(RuntimeError, match="not a resumable"):
        run_checkpoints.find_resume_checkpoint(tmp_path)


def test_resume_refuses_a_changed_config(tmp_path):
    model, optimizer, scheduler = _parts()
    _save(
        tmp_path, model, optimizer, scheduler, step=3, config={"schedule": {"total_steps": 10, "m": [1, 2]}}
    )
    path, payload = run_checkpoints.find_resume_checkpoint(tmp_path)
    with pytest.raises(ValueError, match="schedule.total_steps: 10 -> 20"):
        run_checkpoints.restore_training(
            payload,
            path,
            model=model,
            optimizer=optimizer,
            scheduler=scheduler,
            config={"schedule": {"total_steps": 20, "m": (1, 2)}},
            device=torch.device("cpu"),
        )


def test_code_version_names_the_package():
    import mmsf

    assert run_checkpoints.code_version().startswith(mmsf.__version__)
