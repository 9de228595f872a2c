"""No wrong number with exit 0: non-finite or out-of-range config values are refused naming the key,
training stops when the weights become non-finite, evaluation scores a NaN estimate as an outlier."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml
from train_fixtures import (
    EXPERIMENTS,
    HEIGHT,
    WIDTH,
    run_command,
    tiny_selfsup_config,
    write_kitti_shards,
    write_raw_shards,
)

from mmsf.config import ConfigError, load_config, read_config
from mmsf.evaluation import metrics
from mmsf.training.config import ExperimentConfig, FinetuneConfig

torch.set_num_threads(1)


def _edited(tmp_path, name: str, section: str, key: str, value, cls=ExperimentConfig):
    cfg = read_config(EXPERIMENTS / name)
    cfg[section][key] = value
    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return load_config(path, cls)


@pytest.mark.parametrize("section,key,value,message", [
    ("optimizer", "lr", float("inf"), r"optimizer\.lr: expected a finite number, got inf"),
    ("optimizer", "lr", float("nan"), r"optimizer\.lr: expected a finite number"),
    ("optimizer", "lr", 0.0, r"optimizer: lr must be a finite number > 0, got 0\.0"),
    ("optimizer", "lr", -2e-4, r"optimizer: lr must be a finite number > 0"),
    ("optimizer", "eps", 0.0, r"optimizer: eps must be"),
    ("optimizer", "weight_decay", -1.0, r"optimizer: weight_decay must be a finite number >= 0"),
    ("optimizer", "betas", [0.9, 1.0], r"optimizer: betas\[1\] must lie in \[0, 1\)"),
    ("schedule", "gamma", 2.0, r"schedule: gamma must lie in \(0, 1\]"),
    ("schedule", "gamma", 0.0, r"schedule: gamma must lie in \(0, 1\]"),
    ("loss", "point_weight", -0.2, r"loss\.point_weight must be a finite number >= 0"),
    ("loss", "scale_weights", [0.0, 0.0, 0.0, 0.0], r"loss\.scale_weights: at least one scale"),
    ("loss", "sf_smooth_weight", float("-inf"), r"loss\.sf_smooth_weight: expected a finite number"),
    ("train_data", "height", 0, r"train_data: height, width >= 2"),
    ("train_data", "max_bad_fraction", 0.0, r"train_data: max_bad_fraction must lie in \(0, 1\]"),
    ("train_data", "crop_hw", [0, 5], r"train_data: crop_hw must be at least 2 x 2"),
    ("run", "val_clips", 0, r"run\.val_clips must be >= 1"),
])
def test_out_of_range_numbers_are_refused_naming_the_key(tmp_path, section, key, value, message):
    with pytest.raises(ConfigError, match=r"exp\.yaml: .*" + message):
        _edited(tmp_path, "synthetic_selfsup.yaml", section, key, value)


def test_finetune_config_checks_its_supervised_loss(tmp_path):
    with pytest.raises(ConfigError, match=r"finetune_loss\.baseline must be a finite number > 0"):
        _edited(tmp_path, "synthetic_finetune.yaml", "finetune_loss", "baseline", 0.0, FinetuneConfig)
    cfg = _edited(tmp_path, "synthetic_finetune.yaml", "optimizer", "lr", 4e-5, FinetuneConfig)
    assert cfg.optimizer.lr == 4e-5


def test_yaml_inf_literal_is_refused(tmp_path):
    text = (EXPERIMENTS / "synthetic_selfsup.yaml").read_text().replace("lr: 2.0e-4", "lr: .inf")
    assert "lr: .inf" in text
    (tmp_path / "inf.yaml").write_text(text)
    with pytest.raises(ConfigError, match=r"inf\.yaml: optimizer\.lr: expected a finite number, got inf"):
        load_config(tmp_path / "inf.yaml", ExperimentConfig)


def test_duplicate_keys_and_non_utf8_config_are_refused(tmp_path):
    text = (EXPERIMENTS / "synthetic_selfsup.yaml").read_text()
    dup = text.replace("  lr: 2.0e-4\n", "  lr: 2.0e-4\n  lr: 1.0\n")
    (tmp_path / "dup.yaml").write_text(dup)
    with pytest.raises(ConfigError, match=r"dup\.yaml: invalid YAML \(duplicate key 'lr' \(first on line"):
        load_config(tmp_path / "dup.yaml", ExperimentConfig)
    (tmp_path / "latin1.yaml").write_bytes(text.replace("# ", "# caf\xe9 ", 1).encode("latin-1"))
    with pytest.raises(ConfigError, match=r"latin1\.yaml: not UTF-8 text \(byte 0xe9"):
        load_config(tmp_path / "latin1.yaml", ExperimentConfig)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("shards")
    return write_raw_shards(root / "train", num_clips=4, num_shards=2)


def test_training_stops_when_an_update_makes_the_weights_non_finite(tmp_path):
    """Gradients finite, update not (an infinite learning rate, as before configs refused it): the step
    raises, naming the step, a weight and the rate."""
    from torch import nn

    from mmsf.training import fit
    from mmsf.training.config import RunConfig
    from mmsf.training.distributed import DistInfo
    from mmsf.training.run_checkpoints import TrainingState

    class Step(nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, batch, detach):
            return (self.model(batch) ** 2).mean(), {}, None

    model = nn.Linear(3, 1)
    optimizer = torch.optim.Adam(model.parameters(), lr=float("inf"))
    info = DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))
    run = fit.Run(out_dir=tmp_path, info=info, model=model, step_module=Step(model), optimizer=optimizer,
                  scheduler=torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=[5]), streams=[],
                  validate=None, val_key="x", run_config=RunConfig(), detach_steps=0, total_steps=2,
                  stop_step=2, config={}, state=TrainingState())
    batch = torch.ones(4, 3)
    with pytest.raises(RuntimeError, match=r"step 0: the optimizer update made 2 weight tensors non-finite "
                                           r"\(e\.g\. weight\) at learning rate inf; training stopped"):
        fit.train_step(run, batch)


def test_train_command_with_an_absurd_learning_rate_fails(tmp_path, shards):
    config = tiny_selfsup_config(tmp_path / "exp.yaml", total_steps=12, milestones=(11,), ckpt_interval=20,
                                 val_interval=0)
    cfg = yaml.safe_load(config.read_text())
    cfg["optimizer"]["lr"] = 1e30
    config.write_text(yaml.safe_dump(cfg, sort_keys=False))
    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="training stopped"):
        run_command("train", ["--config", str(config), "--out", str(out), "--train-shards", str(shards),
                              "--device", "cpu"])
    assert not (out / "final.ckpt").exists()


def _gt(h: int = 6, w: int = 8) -> metrics.FrameGT:
    disp = np.full((h, w), 20.0, np.float32)
    flow = np.full((h, w, 2), 4.0, np.float32)
    ones = np.ones((h, w), bool)
    return metrics.FrameGT(disp_occ_0=disp, disp_occ_0_valid=ones, disp_occ_1=disp, disp_occ_1_valid=ones,
                           disp_noc_0=disp, disp_noc_0_valid=ones, disp_noc_1=disp, disp_noc_1_valid=ones,
                           flow_occ=flow, flow_occ_valid=ones, flow_noc=flow, flow_noc_valid=ones,
                           obj_map=np.zeros((h, w), np.int64))


def test_non_finite_estimates_are_outliers_and_counted():
    gt = _gt()
    exact = metrics.FrameEstimate(disp_0=gt.disp_occ_0.copy(), disp_0_valid=gt.disp_occ_0_valid,
                                  disp_1=gt.disp_occ_1.copy(), disp_1_valid=gt.disp_occ_1_valid,
                                  flow=gt.flow_occ.copy(), flow_valid=gt.flow_occ_valid)
    exact.disp_0[0, :4] = np.nan  # 4 NaN pixels of disp_0
    exact.disp_1[1, 0] = np.inf
    exact.flow[2, 0, 1] = -np.inf  # one component of one flow pixel
    counts = metrics.frame_counts(gt=gt, estimate=exact)
    assert counts["non_finite"] == {"disp_0": 4, "disp_1": 1, "flow": 1}
    assert counts["occ"]["D1"][2, :2].tolist() == [4, 48]
    assert counts["occ"]["D2"][2, :2].tolist() == [1, 48]
    assert counts["occ"]["Fl"][2, :2].tolist() == [1, 48]
    assert counts["occ"]["SF"][2, :2].tolist() == [6, 48]
    acc = metrics.DevkitAccumulator()
    acc.add(counts)
    acc.add(metrics.frame_counts(gt=gt, estimate=metrics.FrameEstimate(
        disp_0=gt.disp_occ_0, disp_0_valid=gt.disp_occ_0_valid, disp_1=gt.disp_occ_1,
        disp_1_valid=gt.disp_occ_1_valid, flow=gt.flow_occ, flow_valid=gt.flow_occ_valid)))
    summary = acc.summary()
    assert summary["non_finite_estimates"] == {"disp_0": 4, "disp_1": 1, "flow": 1, "images": 1}
    assert summary["occ"]["D1"]["all"] == pytest.approx(100 * 4 / 96)
    assert "non-finite (NaN/inf) estimates in 1 of 2 images" in metrics.format_table(summary)
    # an all-NaN estimate is 100 % outliers, never better than an untrained network
    nan = np.full_like(gt.disp_occ_0, np.nan)
    all_nan = metrics.FrameEstimate(disp_0=nan, disp_0_valid=gt.disp_occ_0_valid, disp_1=nan,
                                    disp_1_valid=gt.disp_occ_1_valid, flow=np.stack([nan, nan], -1),
                                    flow_valid=gt.flow_occ_valid)
    assert all(metrics.frame_counts(gt=gt, estimate=all_nan)["occ"][m][2, 0] == 48 for m in metrics.METRICS)


def test_evaluate_a_nan_checkpoint_reports_all_outliers(tmp_path):
    from mmsf.commands import evaluate
    from mmsf.models import build_model
    from mmsf.models.checkpoint import save_checkpoint

    data = write_kitti_shards(tmp_path / "kitti", ids=[0, 1], num_shards=1)
    model = build_model("mmsf", encoder_channels=(8, 8, 8, 8, 8), trunk_channels=(8, 8, 8),
                        head_channels=(8, 8), max_displacement=1)
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))
    ckpt = tmp_path / "nan.ckpt"
    save_checkpoint(ckpt, model=model, extra={"config": {"val_data": {"height": HEIGHT, "width": WIDTH}}})
    out = tmp_path / "metrics.json"
    import argparse

    parser = argparse.ArgumentParser()
    evaluate.add_arguments(parser)
    args = parser.parse_args(["--checkpoint", str(ckpt), "--data", str(data), "--device", "cpu", "--quiet",
                              "--out", str(out), "--runtime-repeats", "0"])
    assert evaluate.run(args) == 0
    m = json.loads(out.read_text())
    # the GT flow is 1 px: a NaN flow interpolated to zero motion used to count as correct (Fl 0 %)
    assert all(m["occ"][name]["all"] == 100.0 for name in ("D1", "D2", "Fl", "SF"))
    assert m["non_finite_estimates"]["images"] == 2 and m["non_finite_estimates"]["disp_0"] > 0
