"""Semi-supervised fine-tuning loss against analytically built KITTI-style ground truth."""

import math
from types import SimpleNamespace

import pytest
import torch

from mmsf.config import from_dict
from mmsf.losses.supervised import FinetuneLossConfig, finetune_loss
from mmsf.models.outputs import SceneFlowOutput

B, HG, WG = 2, 30, 100
FX, CX, CY, BASE = 150.0, 49.5, 14.5, 0.54
SCALES = [(16, 48), (8, 24), (4, 12), (2, 6)]
DISP_FRAC, SF = 0.05, (0.3, -0.1, 0.8)


def _gt(*, flow_valid: bool = True) -> SimpleNamespace:
    """Exact GT of a fronto-parallel plane moving by SF, written without mmsf.geometry."""
    d_px = DISP_FRAC * WG
    z = FX * BASE / (d_px + 1e-4)
    v, u = torch.meshgrid(torch.arange(HG, dtype=torch.float64), torch.arange(WG, dtype=torch.float64),
                          indexing="ij")
    x, y = (u - CX) * z / FX, (v - CY) * z / FX
    u2 = FX * (x + SF[0]) / (z + SF[2]) + CX
    v2 = FX * (y + SF[1]) / (z + SF[2]) + CY
    flow = torch.stack([u2 - u, v2 - v]).float()
    gen = torch.Generator().manual_seed(0)

    def valid():
        return torch.rand(B, 1, HG, WG, generator=gen) > 0.4

    k = torch.tensor([[FX, 0, CX], [0, FX, CY], [0, 0, 1.0]]).expand(B, 3, 3).clone()
    flow_valid_mask = valid() if flow_valid else torch.zeros(B, 1, HG, WG, dtype=torch.bool)
    return SimpleNamespace(
        disp_occ_0=torch.full((B, 1, HG, WG), d_px), disp_occ_0_valid=valid(),
        disp_occ_1=torch.full((B, 1, HG, WG), FX * BASE / (z + SF[2])), disp_occ_1_valid=valid(),
        flow_occ=flow.expand(B, 2, HG, WG).clone(), flow_occ_valid=flow_valid_mask, k=k)


def _output(disp_frac=DISP_FRAC, sf=SF, steps=3, grad=False) -> SceneFlowOutput:
    def const(values, hw):
        t = torch.tensor(values, dtype=torch.float32).reshape(1, 1, -1, 1, 1).expand(B, steps, -1, *hw)
        return t.clone().requires_grad_(grad)

    return SceneFlowOutput(disparity=[const([disp_frac], hw) for hw in SCALES],
                           sceneflow_forward=[const(list(sf), hw) for hw in SCALES],
                           sceneflow_backward=[const([-c for c in sf], hw) for hw in SCALES])


def test_perfect_prediction_is_zero_up_to_the_robust_floor():
    selfsup = torch.tensor(1.5)
    total, parts = finetune_loss(selfsup_total=selfsup, output_pp=_output(), gt=_gt(),
                                 config=FinetuneLossConfig())
    assert parts["disp1"].item() < 1e-3 and parts["disp2"].item() < 1e-3
    assert math.isclose(parts["flow"].item(), 8 * 0.01**0.4, rel_tol=1e-3)  # sum of weights x floor
    assert torch.allclose(total, 3 * torch.stack([selfsup, parts["disp"], parts["flow"]]).max())


def test_wrong_predictions_are_penalised():
    config = FinetuneLossConfig()
    _, good = finetune_loss(selfsup_total=torch.tensor(1.0), output_pp=_output(), gt=_gt(), config=config)
    _, wrong_d = finetune_loss(selfsup_total=torch.tensor(1.0), output_pp=_output(disp_frac=0.06), gt=_gt(),
                               config=config)
    _, wrong_sf = finetune_loss(selfsup_total=torch.tensor(1.0), output_pp=_output(sf=(0.0, 0.0, 0.0)),
                                gt=_gt(), config=config)
    # 1 px of disparity error at every scale: D1 = sum of weights x 1 px
    assert math.isclose(wrong_d["disp1"].item(), 8.0, rel_tol=1e-3)
    assert wrong_sf["flow"] > good["flow"] + 1.0 and wrong_sf["disp2"] > good["disp2"] + 0.1
    assert math.isclose(wrong_sf["disp1"].item(), good["disp1"].item(), abs_tol=1e-4)


def test_without_ground_truth_the_selfsup_total_is_returned():
    selfsup = torch.tensor(2.0, requires_grad=True)
    for gt in (None, _gt(flow_valid=False)):
        total, parts = finetune_loss(selfsup_total=selfsup, output_pp=_output(), gt=gt,
                                     config=FinetuneLossConfig())
        assert total is selfsup and set(parts) == {"selfsup", "total"}


def test_gradients_are_finite_and_only_the_last_step_is_supervised():
    out = _output(grad=True, sf=(0.31, -0.1, 0.8))
    total, _ = finetune_loss(selfsup_total=torch.tensor(0.5), output_pp=out, gt=_gt(),
                             config=FinetuneLossConfig())
    grads = torch.autograd.grad(total, out.disparity + out.sceneflow_forward)
    assert all(torch.isfinite(g).all() for g in grads)
    assert all(g[:, :-1].abs().sum() == 0 and g[:, -1].abs().sum() > 0 for g in grads[4:])


def test_epe_flow_penalty_is_the_mean_end_point_error_and_weighs_large_errors_alike():
    gt = _gt()
    # a uniform flow error of 0.3 px and 12 px: the robust penalty's ratio is far below the EPE's 40
    _, perfect = finetune_loss(selfsup_total=torch.tensor(1.0), output_pp=_output(), gt=gt,
                               config=FinetuneLossConfig(flow_penalty="epe"))
    assert perfect["flow"].item() < 1e-3  # no floor: a perfect flow costs nothing
    z = FX * BASE / (DISP_FRAC * WG + 1e-4)
    values = {}
    for penalty in ("robust", "epe"):
        for err_px in (0.3, 12.0):
            # a lateral sf error dx moves every pixel's flow by FX dx / (z + sf_z) exactly
            dx = err_px * (z + SF[2]) / FX
            _, parts = finetune_loss(selfsup_total=torch.tensor(1.0),
                                     output_pp=_output(sf=(SF[0] + dx, SF[1], SF[2])), gt=gt,
                                     config=FinetuneLossConfig(flow_penalty=penalty))
            values[penalty, err_px] = parts["flow"].item()
    weights = sum(FinetuneLossConfig().scale_weights)
    assert math.isclose(values["epe", 12.0], weights * 12.0, rel_tol=1e-3)
    assert math.isclose(values["epe", 0.3], weights * 0.3, rel_tol=1e-2)
    assert values["robust", 12.0] / values["robust", 0.3] < 6  # (12.01 / 0.31)^0.4 = 4.3
    assert values["epe", 12.0] / values["epe", 0.3] > 39


def test_unknown_flow_penalty_is_refused():
    with pytest.raises(ValueError, match="flow_penalty"):
        from_dict(FinetuneLossConfig, {"flow_penalty": "huber"}, "finetune.yaml")
