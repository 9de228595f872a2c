"""The ``official`` preset's gradients against the released implementation's own.

``grads_2threads.json`` and ``grads_1thread.json`` (beside the other golden files; see
``test_golden_official.py``) hold, for the released random initialisation (``init``) and the variant
whose hidden-state splats all run (``splat_variant``), per parameter tensor the L2 norm, the sum and a
random projection ("probe") of the gradient of the released self-supervised loss
(``Loss_SceneFlow_SelfSup_Multi``), in two phases: ``epoch1`` (disparity detached inside the scene-flow
loss, the released first two epochs) and ``epoch3`` (attached).

The released code's gradients are not stable under float summation order: hard thresholds (the
disocclusion masks, the census, the splat's floor) flip single pixels between 1 and 2 threads, and with
them whole gradient terms. So the check is distributional, as the golden files prescribe: per phase, the
per-tensor deviation of our gradients from the 2-thread file must be distributed no wider than the two
released files' deviation from each other (the median; the upper quartile within 25 %), and the tensors
that get no gradient must be the same ones.
"""

from __future__ import annotations

import json
import zlib

import pytest
import torch
from test_golden_official import BASELINE, GOLDEN, _clips, _model, golden, imported  # noqa: F401

from mmsf.losses import RELEASED_SELFSUP_LOSS, SelfSupLossConfig, selfsup_loss
from mmsf.models.official import released_to_ours
from mmsf.models.postprocess import flipped_forward

if not (GOLDEN / "grads_2threads.json").is_file():
    pytest.skip(f"released gradient files not found at {GOLDEN}", allow_module_level=True)

CASES = ("init/epoch1", "init/epoch3", "splat_variant/epoch1", "splat_variant/epoch3")


def _probe_vector(name: str, shape: torch.Size) -> torch.Tensor:
    """The golden files' fixed random direction of tensor ``name`` (released parameter name)."""
    generator = torch.Generator().manual_seed(zlib.crc32(name.encode()))
    return torch.randn(shape, generator=generator, dtype=torch.float64)


def _gradient_stats(model: torch.nn.Module) -> dict[str, dict[str, float] | None]:
    """Per released parameter name: norm, sum and probe of the gradient (None: no gradient)."""
    released = {ours: theirs for theirs, ours in released_to_ours().items()}
    stats: dict[str, dict[str, float] | None] = {}
    for name, param in model.named_parameters():
        theirs = released[name]
        if param.grad is None or not bool(param.grad.any()):
            stats[theirs] = None
            continue
        g = param.grad.detach().double()
        stats[theirs] = {"norm": g.norm().item(), "sum": g.sum().item(),
                         "probe": (g * _probe_vector(theirs, g.shape)).sum().item()}
    return stats


@pytest.fixture(scope="module")
def ours(imported, golden):  # noqa: F811
    """Our gradients and total loss for every case, computed once (2 threads, as the golden files)."""
    left, right, k_left, k_right = _clips(golden)
    result = {}
    for case in CASES:
        weights, phase = case.split("/")
        model = _model(imported, golden, weights).train()
        with torch.no_grad():
            right_view = flipped_forward(model, right, k_right)  # the released right-view pass
        output = model(left, k_left)
        total, _ = selfsup_loss(left=left, right=right, k_left=k_left, output=output,
                                disparity_right=right_view.disparity, baseline=BASELINE,
                                detach_disparity=phase == "epoch1", config=RELEASED_SELFSUP_LOSS)
        total.backward()
        result[case] = {"total_loss": total.item(), "params": _gradient_stats(model)}
    return result


def _released(threads: str) -> dict:
    return json.loads((GOLDEN / f"grads_{threads}.json").read_text())["grads"]


def _deviation(a: dict | None, ref: dict | None) -> float:
    """max(|Δnorm|, |Δprobe|) / norm of the reference: the golden files' per-tensor measure."""
    return max(abs(a["norm"] - ref["norm"]), abs(a["probe"] - ref["probe"])) / ref["norm"]


def _quantile(values: list[float], q: float) -> float:
    return float(torch.tensor(values, dtype=torch.float64).quantile(q))


@pytest.mark.parametrize("case", CASES)
def test_official_gradients_spread_like_the_released_code_with_itself(ours, case):
    two, one = _released("2threads")[case], _released("1thread")[case]
    mine = ours[case]
    # The loss value first: the same clip and weights must give the released total (float noise only).
    assert mine["total_loss"] == pytest.approx(two["loss"]["total_loss"], rel=5e-3), case
    ref = two["params"]
    assert set(mine["params"]) == set(ref), "parameter names differ from the released model's"
    no_grad_ref = {k for k, v in ref.items() if v is None}
    no_grad_ours = {k for k, v in mine["params"].items() if v is None}
    assert no_grad_ours == no_grad_ref, (f"{case}: tensors without gradient differ: "
                                         f"only ours {sorted(no_grad_ours - no_grad_ref)}, "
                                         f"only released {sorted(no_grad_ref - no_grad_ours)}")
    names = sorted(set(ref) - no_grad_ref)
    ours_dev = [_deviation(mine["params"][k], ref[k]) for k in names]
    self_dev = [_deviation(one["params"][k], ref[k]) for k in names]
    # Median: no wider than the released code with itself. Upper quartile: one sample of float noise
    # against another, so 25 % slack (measured, 2 threads: ours 0.020 against 0.019 at init/epoch3).
    for q, slack in ((0.5, 1.0), (0.75, 1.25)):
        assert _quantile(ours_dev, q) <= slack * _quantile(self_dev, q), (
            f"{case}: quantile {q} of the per-tensor deviation: ours {_quantile(ours_dev, q):.3g} against "
            f"the released code's own 1 vs 2 threads {_quantile(self_dev, q):.3g}")


def test_a_real_convention_change_is_caught(imported, golden):  # noqa: F811
    """The check has teeth: the loss with our default (non-released) conventions fails it."""
    left, right, k_left, k_right = _clips(golden)
    model = _model(imported, golden, "splat_variant").train()
    with torch.no_grad():
        right_view = flipped_forward(model, right, k_right)
    output = model(left, k_left)
    total, _ = selfsup_loss(left=left, right=right, k_left=k_left, output=output,
                            disparity_right=right_view.disparity, baseline=BASELINE,
                            detach_disparity=True, config=SelfSupLossConfig())
    total.backward()
    stats = _gradient_stats(model)
    two, one = _released("2threads")["splat_variant/epoch1"], _released("1thread")["splat_variant/epoch1"]
    names = sorted(k for k, v in two["params"].items() if v is not None and stats[k] is not None)
    ours_dev = [_deviation(stats[k], two["params"][k]) for k in names]
    self_dev = [_deviation(one["params"][k], two["params"][k]) for k in names]
    assert _quantile(ours_dev, 0.5) > _quantile(self_dev, 0.5)
