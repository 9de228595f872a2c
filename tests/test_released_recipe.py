"""The experiment that reproduces the released training: the official network and the released loss."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from mmsf.config import load_config
from mmsf.losses import RELEASED_SELFSUP_LOSS, SelfSupLossConfig
from mmsf.models import build_model
from mmsf.models.postprocess import flipped_forward
from mmsf.training.config import ExperimentConfig

EXPERIMENTS = Path(__file__).resolve().parent.parent / "configs" / "experiments"


def test_released_experiment_is_the_kitti_recipe_with_released_network_and_loss():
    released = load_config(EXPERIMENTS / "kitti_selfsup_released.yaml", ExperimentConfig)
    ours = load_config(EXPERIMENTS / "kitti_selfsup.yaml", ExperimentConfig)
    assert released.loss == RELEASED_SELFSUP_LOSS
    assert released.model.preset == "official" and released.model.overrides == {}
    # Only the network and the loss conventions differ from our KITTI recipe.
    assert dataclasses.replace(released, model=ours.model, loss=ours.loss) == ours


def test_released_loss_preset_sets_exactly_the_three_conventions():
    diff = {f.name for f in dataclasses.fields(SelfSupLossConfig)
            if getattr(RELEASED_SELFSUP_LOSS, f.name) != getattr(SelfSupLossConfig(), f.name)}
    assert diff == {"official_border_propagation", "released_disparity_warp", "inside_tolerance"}
    assert RELEASED_SELFSUP_LOSS.inside_tolerance == 0.0


@pytest.mark.parametrize("value", [-1e-3, 1.0, float("nan")])
def test_inside_tolerance_out_of_range_is_refused(value):
    with pytest.raises(ValueError, match="inside_tolerance"):
        SelfSupLossConfig(inside_tolerance=value)


def test_official_preset_mirrors_the_principal_point_as_released():
    assert build_model("official").released_flip_intrinsics is True
    assert build_model("mmsf").released_flip_intrinsics is False


@pytest.mark.parametrize(("released", "offset"), [(False, 1), (True, 0)])
def test_flipped_forward_follows_the_models_principal_point_convention(released, offset):
    seen = {}
    model = build_model("official" if released else "mmsf").eval()
    original = model.forward

    def spy(frames, intrinsics):
        seen["k"] = intrinsics
        return original(frames, intrinsics)

    model.forward = spy
    frames = torch.rand(1, 3, 3, 32, 48)
    k = torch.tensor([[[40.0, 0.0, 20.0], [0.0, 40.0, 15.0], [0.0, 0.0, 1.0]]])
    with torch.no_grad():
        flipped_forward(model, frames, k)
    assert seen["k"][0, 0, 2].item() == pytest.approx(48 - offset - 20.0)  # W - cx or W - 1 - cx
