"""Iteration-based schedule, the detach window, and the single-process distributed helpers."""

from __future__ import annotations

import pytest
import torch

from mmsf.training.distributed import (
    DistInfo,
    all_gather_objects,
    all_reduce_mean,
    all_reduce_sum,
    init_distributed,
    resolve_device,
)
from mmsf.training.schedule import (
    KITTI_DETACH_STEPS,
    PAPER_FINETUNE_MILESTONES,
    PAPER_SELFSUP_MILESTONES,
    build_scheduler,
    check_milestones,
    detach_disparity_at,
    learning_rate_at,
)


def test_paper_selfsup_schedule_values():
    def lr(step):
        return learning_rate_at(step=step, base_lr=2e-4, milestones=PAPER_SELFSUP_MILESTONES, gamma=0.5)

    assert lr(0) == 2e-4
    assert lr(149_999) == 2e-4
    assert lr(150_000) == 1e-4
    assert lr(250_000) == 5e-5
    assert lr(300_000) == 2.5e-5
    assert lr(399_999) == pytest.approx(2e-4 / 16)


def test_paper_finetune_schedule_values():
    lrs = [
        learning_rate_at(step=s, base_lr=4e-5, milestones=PAPER_FINETUNE_MILESTONES, gamma=0.5)
        for s in (0, 9_999, 10_000, 20_000, 30_000, 35_000, 40_000, 44_999)
    ]
    assert lrs == pytest.approx([4e-5, 4e-5, 2e-5, 1e-5, 5e-6, 2.5e-6, 1.25e-6, 1.25e-6])


def test_scheduler_stepped_per_iteration_matches_the_formula():
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.Adam([param], lr=1.0)
    milestones = (3, 5, 6)
    scheduler = build_scheduler(optimizer, milestones=milestones, gamma=0.5)
    for step in range(9):
        # the lr in effect for the update of `step`
        assert optimizer.param_groups[0]["lr"] == learning_rate_at(
            step=step, base_lr=1.0, milestones=milestones, gamma=0.5
        )
        optimizer.step()
        scheduler.step()


def test_detach_window_is_two_kitti_epochs():
    assert KITTI_DETACH_STEPS == 12_660
    assert detach_disparity_at(step=0, detach_steps=KITTI_DETACH_STEPS)
    assert detach_disparity_at(step=12_659, detach_steps=KITTI_DETACH_STEPS)
    assert not detach_disparity_at(step=12_660, detach_steps=KITTI_DETACH_STEPS)
    assert not detach_disparity_at(step=0, detach_steps=0)


@pytest.mark.parametrize(
    "milestones,total", [((5, 3), 10), ((3, 3), 10), ((0, 4), 10), ((4, 10), 10), ((), 0)]
)
def test_bad_milestones_are_rejected(milestones, total):
    with pytest.raises(ValueError, match="schedule"):
        check_milestones(milestones=milestones, total_steps=total)


def test_single_process_distributed_helpers(monkeypatch):
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    info = init_distributed(device_choice="cpu")
    assert info == DistInfo(rank=0, local_rank=0, world_size=1, device=torch.device("cpu"))
    assert info.is_main and not info.distributed
    assert all_reduce_mean({"a": 2.0, "b": 4.0}, info=info) == {"a": 2.0, "b": 4.0}
    assert all_reduce_sum({"a": 3}, info=info) == {"a": 3.0}
    assert all_gather_objects("x", info=info) == ["x"]


def test_device_choice_errors(monkeypatch):
    with pytest.raises(ValueError, match="--device"):
        resolve_device("gpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(RuntimeError, match="cuda"):
        resolve_device("cuda")
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(RuntimeError, match="WORLD_SIZE"):
        init_distributed(device_choice="cpu")


def test_warmup_scheduler_ramps_linearly_then_follows_the_milestones():
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.Adam([param], lr=2.0)
    scheduler = build_scheduler(optimizer, milestones=(6, 8), gamma=0.5, warmup_steps=4)
    seen = []
    for step in range(10):
        lr = optimizer.param_groups[0]["lr"]
        assert lr == pytest.approx(learning_rate_at(step=step, base_lr=2.0, milestones=(6, 8), gamma=0.5,
                                                    warmup_steps=4))
        seen.append(lr)
        optimizer.step()
        scheduler.step()
    assert seen == pytest.approx([0.5, 1.0, 1.5, 2.0, 2.0, 2.0, 1.0, 1.0, 0.5, 0.5])
    state = scheduler.state_dict()  # resumable like the plain schedule
    again = build_scheduler(torch.optim.Adam([param], lr=2.0), milestones=(6, 8), gamma=0.5, warmup_steps=4)
    again.load_state_dict(state)
    assert again.last_epoch == scheduler.last_epoch
