"""The shipped experiment YAMLs load strictly and hold the paper's recipe."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from mmsf.config import ConfigError, load_config, read_config
from mmsf.training.config import ExperimentConfig, FinetuneConfig
from mmsf.training.schedule import (
    KITTI_DETACH_STEPS,
    PAPER_FINETUNE_MILESTONES,
    PAPER_FINETUNE_STEPS,
    PAPER_SELFSUP_MILESTONES,
    PAPER_SELFSUP_STEPS,
)

EXPERIMENTS = Path(__file__).resolve().parent.parent / "configs" / "experiments"


def test_kitti_selfsup_is_the_paper_recipe():
    cfg = load_config(EXPERIMENTS / "kitti_selfsup.yaml", ExperimentConfig)
    assert (cfg.optimizer.lr, cfg.optimizer.betas, cfg.optimizer.weight_decay) == (2e-4, (0.9, 0.999), 0.0)
    assert (
        cfg.schedule.total_steps == PAPER_SELFSUP_STEPS
        and cfg.schedule.milestones == PAPER_SELFSUP_MILESTONES
    )
    assert cfg.schedule.gamma == 0.5 and cfg.detach_steps == KITTI_DETACH_STEPS
    assert (
        cfg.train_data.height,
        cfg.train_data.width,
        cfg.train_data.frames,
        cfg.train_data.batch_size,
    ) == (256, 832, 5, 1)
    assert cfg.train_data.crop_hw == (370, 1224) and cfg.train_data.scale_range == (0.93, 1.0)
    assert cfg.train_data.resampled and not cfg.val_data.augment and not cfg.val_data.resampled
    assert cfg.loss.scale_weights == (4.0, 2.0, 1.0, 1.0) and cfg.loss.sf_smooth_weight == 1000.0


@pytest.mark.parametrize(
    "name,epoch", [("kitti_finetune_stage1.yaml", 160), ("kitti_finetune_stage2.yaml", 200)]
)
def test_kitti_finetune_stages(name, epoch):
    cfg = load_config(EXPERIMENTS / name, FinetuneConfig)
    assert cfg.optimizer.lr == 4e-5 and cfg.detach_steps == 0
    assert cfg.schedule.total_steps == PAPER_FINETUNE_STEPS
    assert cfg.schedule.milestones == PAPER_FINETUNE_MILESTONES
    assert cfg.kitti_data.flip_p == 0.0 and cfg.raw_data.flip_p == 0.5
    assert cfg.kitti_data.scale_range == (0.94, 1.0) and cfg.kitti_data.epoch_samples == epoch
    assert (cfg.val_data is not None) == (epoch == 160)


def test_synthetic_recipes_load():
    selfsup = load_config(EXPERIMENTS / "synthetic_selfsup.yaml", ExperimentConfig)
    finetune = load_config(EXPERIMENTS / "synthetic_finetune.yaml", FinetuneConfig)
    assert selfsup.schedule.total_steps <= 2000 and finetune.schedule.total_steps <= 1000
    assert selfsup.train_data.height * selfsup.train_data.width <= 96 * 320


def test_long_recipe_is_the_main_recipe_run_longer():
    """configs/pipeline_long.yaml's experiment differs from the main one only in length and cadence."""
    main = load_config(EXPERIMENTS / "synthetic_selfsup.yaml", ExperimentConfig)
    long = load_config(EXPERIMENTS / "synthetic_selfsup_long.yaml", ExperimentConfig)
    assert long.schedule.total_steps == 5 * main.schedule.total_steps
    assert long.schedule.milestones == tuple(5 * m for m in main.schedule.milestones)
    assert long.detach_steps == long.schedule.total_steps and main.detach_steps == main.schedule.total_steps
    assert (long.model, long.loss, long.optimizer, long.train_data) == (
        main.model, main.loss, main.optimizer, main.train_data,
    )
    pipeline = yaml.safe_load((EXPERIMENTS.parent / "pipeline_long.yaml").read_text())
    assert pipeline["train"]["experiment"] == "configs/experiments/synthetic_selfsup_long.yaml"


def test_wild_recipes_differ_from_their_references_only_in_the_in_the_wild_switches():
    """wild_synthetic{,_long}.yaml against their assumed-camera references and each other: the same data,
    optimiser and schedule; the in-the-wild runs alone normalise the disparity and fit its scale, with
    the synthetic recipe's options (mean normalisation, the scale searched on the disparity term, the
    f = 0.58 W convention camera)."""
    runs = {name: load_config(EXPERIMENTS / f"{name}.yaml", ExperimentConfig)
            for name in ("wild_synthetic", "wild_synthetic_assumed", "wild_synthetic_long",
                         "wild_synthetic_long_assumed")}
    for wild, ref in (("wild_synthetic", "wild_synthetic_assumed"),
                      ("wild_synthetic_long", "wild_synthetic_long_assumed")):
        w, r = runs[wild], runs[ref]
        assert (w.model.preset, w.model.overrides) == (
            "wild", {"disparity_normalization_mode": "mean", "convention_focal_per_width": 0.5809})
        assert (r.model.preset, r.model.overrides) == ("mmsf", {})
        assert w.loss.disparity_fit and not r.loss.disparity_fit
        assert w.loss.disparity_fit_mode == "search"
        same = dataclasses.replace(w.loss, disparity_fit=False, disparity_fit_mode="affine")
        assert same == r.loss
        assert (w.train_data, w.optimizer, w.schedule, w.detach_steps) == (
            r.train_data, r.optimizer, r.schedule, r.detach_steps)
    main, long = runs["wild_synthetic"], runs["wild_synthetic_long"]
    assert long.schedule.total_steps == 4 * main.schedule.total_steps
    assert (long.model, long.loss, long.train_data, long.optimizer) == (
        main.model, main.loss, main.train_data, main.optimizer)


@pytest.mark.parametrize(("overrides", "message"), [
    ({"disparity_normalization_mode": "median"},
     r"disparity_normalization_mode must be one of \['layer', 'mean'\]"),
    ({"no_such_option": 1}, r"unknown model option\(s\) \['no_such_option'\]"),
    ({"convention_focal_per_width": -1}, "convention_focal_per_width must be None or > 0"),
    ({"convention_focal_per_width": float("inf")}, "convention_focal_per_width must be None or > 0"),
    # what a typo or a YAML special value would otherwise train (loss=nan) or crash (TypeError) with
    ({"baseline": float("nan")}, "overrides: baseline must be a finite number > 0, got nan"),
    ({"disparity_scale": float("inf")}, "overrides: disparity_scale must be a finite number > 0, got inf"),
    ({"disparity_scale": -0.3}, "overrides: disparity_scale must be a finite number > 0, got -0.3"),
    ({"sceneflow_init_scale": float("inf")}, "sceneflow_init_scale must be a finite number > 0, got inf"),
    ({"max_displacement": 4.5}, "overrides: max_displacement must be an integer >= 0, got 4.5"),
    ({"trunk_channels": ["32", 32, 24]}, r"trunk_channels must be a non-empty list of positive integers"),
    ({"lstm": "yes"}, "overrides: lstm must be true or false, got 'yes'"),
])
def test_bad_model_overrides_are_refused_at_load_naming_the_file(tmp_path, overrides, message):
    data = read_config(EXPERIMENTS / "wild_synthetic.yaml")
    data["model"]["overrides"] = overrides
    path = tmp_path / "bad_model.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=rf"bad_model\.yaml: model: .*{message}"):
        load_config(path, ExperimentConfig)


def test_unknown_key_names_the_key_and_file(tmp_path):
    data = read_config(EXPERIMENTS / "synthetic_selfsup.yaml")
    data["run"]["ckpt_every"] = 5
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"bad\.yaml.*ckpt_every"):
        load_config(path, ExperimentConfig)


@pytest.mark.parametrize(
    "section,key,value,message",
    [
        ("schedule", "milestones", [5, 3], "strictly increasing"),
        ("run", "ckpt_interval", 0, "ckpt_interval"),
    ],
)
def test_bad_values_are_rejected(tmp_path, section, key, value, message):
    data = read_config(EXPERIMENTS / "synthetic_selfsup.yaml")
    data[section][key] = value
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=message):
        load_config(path, ExperimentConfig)


def test_seed_offset_moves_both_seeds_and_nothing_else():
    from mmsf.commands.train import offset_seeds

    base = load_config(EXPERIMENTS / "wild_synthetic.yaml", ExperimentConfig)
    assert offset_seeds(base, 0) is base
    moved = offset_seeds(base, 2)
    assert (moved.run.seed, moved.train_data.seed) == (base.run.seed + 2, base.train_data.seed + 2)
    assert moved.val_data == base.val_data  # the validation pass stays the same for every replica
    assert dataclasses.replace(moved, run=base.run, train_data=base.train_data) == base
    with pytest.raises(ValueError, match="--seed-offset must be >= 0"):
        offset_seeds(base, -1)
