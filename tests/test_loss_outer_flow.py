"""The optional outer-flow term (SelfSupLossConfig.outer_flow_weight, not in the paper): it trains the
first step's backward and the last step's forward flow, which the released loss never touches."""

import dataclasses

import torch
from test_loss_selfsup import DEFAULT, _clip, _k, _output

from mmsf.losses.selfsup import selfsup_loss

OUTER = dataclasses.replace(DEFAULT, outer_flow_weight=1.0)


def _loss(config, out, right_disp, frames=5):
    left, right = _clip(frames)
    return selfsup_loss(left=left, right=right, k_left=_k(), output=out, disparity_right=right_disp,
                        baseline=torch.full((left.shape[0],), 0.54), detach_disparity=False, config=config)


def _outer_grads(config):
    out, right_disp = _output(3, grad=True)
    total, parts = _loss(config, out, right_disp)
    total.backward()
    fwd_last = out.sceneflow_forward[0].grad[:, -1].abs().sum()
    bwd_first = out.sceneflow_backward[0].grad[:, 0].abs().sum()
    return fwd_last, bwd_first, parts


def test_released_loss_never_trains_the_outer_flows():
    fwd_last, bwd_first, parts = _outer_grads(DEFAULT)
    assert fwd_last == 0 and bwd_first == 0 and "sf_outer" not in parts


def test_outer_term_trains_them():
    fwd_last, bwd_first, parts = _outer_grads(OUTER)
    assert fwd_last > 0 and bwd_first > 0 and parts["sf_outer"] > 0


def test_outer_term_prefers_the_true_outer_flows():
    good, right_disp = _output(3)
    _, good_parts = _loss(OUTER, good, right_disp)
    bad, _ = _output(3)
    bad.sceneflow_forward[0][:, -1] *= -1  # the last forward flow mirrors the backward one
    bad.sceneflow_backward[0][:, 0] *= -1
    _, bad_parts = _loss(OUTER, bad, right_disp)
    assert bad_parts["sf_outer"] > 1.5 * good_parts["sf_outer"]
    # the inner pairs are untouched by the outer flows
    assert torch.isclose(bad_parts["sf_photo"], good_parts["sf_photo"])
