"""The ``official`` preset against numbers produced by the released implementation itself.

The golden case (visinf/multi-mono-sf at 8e71381, run on CPU; 128x416, a 5-frame stereo clip, the
released random initialisation and a variant whose hidden-state splats all run) lives outside this
repository, in ``shared/golden/multi-mono-sf-128x416/`` beside the checkout (or ``$MMSF_GOLDEN_DIR``).
The weights travel the user's path: ``mmsf import-official`` on the released state dict, then
``load_checkpoint``. Tolerances are the ones the golden case's README suggests (float noise of the
released code across thread counts, well below every convention difference).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import pytest
import torch

from mmsf.cli import main as mmsf_main
from mmsf.losses import RELEASED_SELFSUP_LOSS, SelfSupLossConfig, selfsup_loss
from mmsf.losses.census import zero_border
from mmsf.losses.occlusion import stereo_disocclusion_mask
from mmsf.models.checkpoint import load_checkpoint
from mmsf.models.official import convert_state_dict
from mmsf.models.postprocess import flipped_forward

GOLDEN = Path(os.environ.get("MMSF_GOLDEN_DIR")
              or Path(__file__).resolve().parents[2] / "shared" / "golden" / "multi-mono-sf-128x416")
if not (GOLDEN / "state_dict.pt").is_file():
    pytest.skip(f"golden files of the released implementation not found at {GOLDEN}", allow_module_level=True)

BASELINE = torch.tensor([0.54])
# (atol, rtol) per output, from the golden README.
FORWARD_TOL = {"init": {"sf": (2e-4, 1e-5), "disp": (1e-5, 0.0)},
               "splat_variant": {"sf": (1e-6, 0.0), "disp": (1e-5, 0.0)}}
LOSS_RTOL = {"init": {"dp": 1e-4, "sf": 1e-4, "total_loss": 1e-4, "s_2": 1e-3, "s_3": 1e-3},
             "splat_variant": {"dp": 1e-4, "sf": 5e-3, "total_loss": 5e-3, "s_2": 5e-3, "s_3": 1e-2}}


@pytest.fixture(scope="module")
def golden():
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # the thread count the golden numbers were made with
    yield {
        "input": torch.load(GOLDEN / "input.pt"),
        "outputs": torch.load(GOLDEN / "outputs.pt"),
        "variant": torch.load(GOLDEN / "outputs_splat_variant.pt"),
        "loss": json.loads((GOLDEN / "loss.json").read_text()),
    }
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """The released state dict converted by the user's command, loaded by the user's function."""
    out = tmp_path_factory.mktemp("golden") / "official.pt"
    assert mmsf_main(["import-official", str(GOLDEN / "state_dict.pt"), "--out", str(out)]) == 0
    return out


def _model(imported, golden, weights: str):
    model = load_checkpoint(imported)
    if weights == "splat_variant":
        full = torch.load(GOLDEN / "state_dict.pt")
        full.update(golden["variant"]["state_dict_overrides"])
        model.load_state_dict(convert_state_dict(full, model.state_dict()))
    return model


def _clips(golden):
    inp = golden["input"]
    # The golden README's conversion rule: exactly the floats the released model was fed.
    left = inp["input_left_aug_uint8"].float().div(255)
    right = inp["input_right_aug_uint8"].float().div(255)
    assert abs(left.double().sum().item() - inp["checks"]["input_left_aug_sum_f64"]) < 1e-3
    return left, right, inp["input_k_l_aug"], inp["input_k_r_aug"]


@pytest.mark.parametrize("weights", ["init", "splat_variant"])
def test_official_forward_matches_released_outputs(imported, golden, weights):
    model = _model(imported, golden, weights).eval()
    left, _, k_left, _ = _clips(golden)
    with torch.no_grad():
        out = model(left, k_left)
    ref = golden["outputs"] if weights == "init" else golden["variant"]
    tol = FORWARD_TOL[weights]
    ours = {"sf_f": out.sceneflow_forward, "sf_b": out.sceneflow_backward, "disp_1": out.disparity}
    for name, maps in ours.items():
        atol, rtol = tol["disp" if name == "disp_1" else "sf"]
        assert len(maps) == len(ref[name]) == 4
        for s, (a, r) in enumerate(zip(maps, ref[name])):
            a = a[0]  # (1, S, C, h, w) -> (S, C, h, w): row j is centre frame j + 1, as released
            assert a.shape == r.shape, (name, s)
            err = (a - r).abs()
            bound = atol + rtol * r.abs()
            assert bool((err <= bound).all()), (
                f"{weights} {name} scale {s}: max |ours - released| {err.max().item():.3g} "
                f"(|ref| <= {r.abs().max().item():.3g}, atol {atol}, rtol {rtol})")


@pytest.fixture(scope="module")
def train_outputs(imported, golden):
    """Per weight set: the train-mode left-view output and the released right-view pass (computed once)."""
    left, right, k_left, k_right = _clips(golden)
    cache = {}
    for weights in ("init", "splat_variant"):
        model = _model(imported, golden, weights).train()  # train mode, disparity detached: curr_epoch = 1
        with torch.no_grad():
            # The released right-view pass: flipped clip, cx' = W - cx (the official preset's convention).
            cache[weights] = (model(left, k_left), flipped_forward(model, right, k_right))
    return cache


def _loss_parts(train_outputs, golden, weights: str, config: SelfSupLossConfig):
    left, right, k_left, _ = _clips(golden)
    output, right_view = train_outputs[weights]

    def parts(cfg):
        return selfsup_loss(left=left, right=right, k_left=k_left, output=output,
                            disparity_right=right_view.disparity, baseline=BASELINE, detach_disparity=True,
                            config=cfg)[1]

    per_scale = []
    for s in range(4):  # one-hot scale weights isolate the raw terms of one scale
        weights_s = tuple(1.0 if i == s else 0.0 for i in range(4))
        per_scale.append(parts(dataclasses.replace(config, scale_weights=weights_s)))
    whole = parts(config)
    summary = {"dp": whole["dp"], "sf": whole["sf"], "total_loss": whole["total"],
               "s_2": sum(p["sf_photo"] for p in per_scale), "s_3": sum(p["sf_point"] for p in per_scale)}
    return {k: float(v) for k, v in summary.items()}, per_scale


def _rel(a: float, b: float) -> float:
    return abs(a - b) / abs(b)


@pytest.mark.parametrize("weights", ["init", "splat_variant"])
def test_released_loss_preset_matches_released_loss(train_outputs, golden, weights):
    summary, per_scale = _loss_parts(train_outputs, golden, weights, RELEASED_SELFSUP_LOSS)
    ref = golden["loss"][weights]
    for key, rtol in LOSS_RTOL[weights].items():
        assert _rel(summary[key], ref["loss"][key]) <= rtol, (
            f"{weights} {key}: ours {summary[key]:.7g}, released {ref['loss'][key]:.7g}")
    right_view = train_outputs[weights][1]
    # Per scale the exact inside test's float noise is not averaged over scales: the README's loosest
    # total tolerance (still below the border leak's +2 % on s_3).
    noisy = 1e-2
    for s, parts in enumerate(per_scale):
        depth = ref["per_scale"]["depth_loss_left_img"][s]
        # The census of the disparity term: float noise only (no inside test involved).
        assert float(parts["dp"]) == pytest.approx(depth["loss_dp_l_incl_smooth"], rel=1e-5)
        sceneflow = ref["per_scale"]["sceneflow_loss"][s]
        assert float(parts["sf_smooth"]) == pytest.approx(sceneflow["loss_3d_s"], rel=1e-4)
        for ours, theirs in (("sf", "sceneflow_loss"), ("sf_photo", "loss_im"), ("sf_point", "loss_pts")):
            assert float(parts[ours]) == pytest.approx(sceneflow[theirs], rel=noisy), (s, ours)
        # The stereo mask after the census zeroed its border in place (the released leak).
        visible = stereo_disocclusion_mask(disparity_right=right_view.disparity[s][0])
        border_zeroed = zero_border(visible, RELEASED_SELFSUP_LOSS.census_border)
        mean_after = border_zeroed.float().mean().item()
        assert mean_after == pytest.approx(depth["left_occ_mean_after_call"], abs=1e-6)


@pytest.mark.parametrize(("switch", "value", "key"), [
    ("inside_tolerance", 1e-4, "s_3"),  # tolerant inside test
    ("official_border_propagation", False, "s_3"),  # no border leak
    ("released_disparity_warp", False, "dp"),  # d * W instead of d * (W - 1)
])
def test_each_default_convention_is_a_real_switchable_departure(train_outputs, golden, switch, value, key):
    """Each of our default conventions alone moves the released loss by more than its float noise."""
    config = dataclasses.replace(RELEASED_SELFSUP_LOSS, **{switch: value})
    summary, _ = _loss_parts(train_outputs, golden, "splat_variant", config)
    released = golden["loss"]["splat_variant"]["loss"][key]
    noise = 1e-5 if key == "dp" else LOSS_RTOL["splat_variant"][key]  # dp is reproduced to 0 relative error
    assert _rel(summary[key], released) > noise, (switch, summary[key], released)
