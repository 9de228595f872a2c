"""The batched network against a literal, sequential transcription of the released forward pass.

The reference follows the released control flow call by call (released models/model_monosceneflow.py,
MonoSceneFlow.run_multi and run_multiframe): one direction at a time, forward before backward, a stateful
per-level cell, the disocclusion/validity test inside every state warp. It reuses only the separately tested
primitives (encoder/decoder layers, softsplat, warping).
"""

import pytest
import torch
import torch.nn.functional as F

from mmsf import geometry
from mmsf.models import build_model
from mmsf.models.correlation import cost_volume
from mmsf.models.warping import sceneflow_to_optical_flow, warp_by_sceneflow
from mmsf.ops.splatting import softsplat


@pytest.fixture(autouse=True)
def _single_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def interp(x, like):
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=True)


def normalize(x):
    mean, var = x.mean(dim=(1, 2, 3), keepdim=True), x.var(dim=(1, 2, 3), keepdim=True)
    return (x - mean) / torch.sqrt(var + 1e-16)


# The settings each preset must have, written here rather than read from the model, so that a preset
# built with the wrong quirks cannot pass (released: models/modules_sceneflow.py, featprop_softsplat and
# MonoSceneFlowDecoder_LSTM).
EXPECTED = {
    "official": {"scale_flow": False, "validity": "learned", "reset_scope": "batch", "shared_cell": True},
    "mmsf": {"scale_flow": True, "validity": "cosine", "reset_scope": "sample", "shared_cell": False},
}


def featprop(x, flow, disp, feat1, feat2, prop, settings, log):
    flow_full_h, flow_full_w = flow.shape[-2:]
    flow, disp = interp(flow, x), interp(disp, x)
    if settings["scale_flow"]:  # mmsf's fix; the released code splats the full-resolution pixel flow
        factor = torch.tensor([x.shape[-1] / flow_full_w, x.shape[-2] / flow_full_h])
        flow = flow * factor.reshape(1, 2, 1, 1)
    b, _, h, w = flow.shape
    disocc = (softsplat(torch.ones(b, 1, h, w), flow, mode="summation") > 0.5).float()
    metric = -20.0 * (0.4 - disp)
    x_warp = softsplat(x, flow, mode="softmax", metric=metric)
    f_warp = softsplat(feat1, flow, mode="softmax", metric=metric)
    score = (f_warp * feat2).sum(1, keepdim=True)
    if settings["validity"] == "learned":
        valid = (prop.validity(score) > 0.5).float()
    else:
        cos = score / (f_warp.norm(dim=1, keepdim=True) * feat2.norm(dim=1, keepdim=True) + 1e-8)
        valid = (cos > settings.get("threshold", 0.5)).float()
    if settings["reset_scope"] == "batch":
        keep = torch.full((b, 1, 1, 1), float(disocc.sum() >= b * h * w / 2))
    else:
        keep = (disocc.sum(dim=(1, 2, 3), keepdim=True) >= h * w / 2).float()
    out = x_warp * valid * keep
    log.append({"level_hw": (h, w), "valid": valid.mean().item(), "nonzero": bool(out.abs().sum() > 0)})
    return out


def decode(dec, lvl, inp, h_prev, cells, key, context, settings, log):
    """One released decoder call; ``cells[key]`` is the stateful cell (shared by directions if key is)."""
    x_curr = dec.trunk(inp)
    if lvl == 0 or h_prev is None:
        cells[key] = dec.lstm.cell_init(x_curr) if dec.lstm is not None else None
    else:
        h_w = featprop(h_prev, *context, dec.propagation, settings, log)
        c_w = featprop(cells[key], *context, dec.propagation, settings, log)
        x_curr, cells[key] = dec.lstm(x_curr, h_w, c_w)
    return x_curr, dec.sceneflow_head(x_curr), dec.disparity_head(x_curr)


def reference_forward(model, frames, k, settings, log):
    b, t, _, h, w = frames.shape
    pyramids = [model.encoder(frames[:, i]) + [frames[:, i]] for i in range(t)]
    cells, prev, outputs = {}, None, []
    for tt in range(1, t - 1):
        f0, f1, f2 = pyramids[tt - 1], pyramids[tt], pyramids[tt + 1]
        fl = None if prev is None else sceneflow_to_optical_flow(prev[0], prev[1], k, baseline=0.54)
        sfs_f, sfs_b, dps, outs_f, outs_b = [], [], [], [], []
        sf_f = sf_b = dp = xo_f = xo_b = None
        for lvl in range(4):
            dec = model.decoders[lvl]
            x0, x1, x2 = f0[lvl], f1[lvl], f2[lvl]
            kl = geometry.scale_intrinsics(k, x1.shape[-1] / w, x1.shape[-2] / h)
            if lvl == 0:
                x0_w, x2_w = x0, x2
            else:
                sf_f, sf_b, dp = interp(sf_f, x1), interp(sf_b, x1), interp(dp, x1)
                xo_f = interp(model.upconvs[lvl - 1](xo_f), x1)
                xo_b = interp(model.upconvs[lvl - 1](xo_b), x1)
                x2_w = warp_by_sceneflow(x2, sf_f, dp, kl, baseline=0.54)
                x0_w = warp_by_sceneflow(x0, sf_b, dp, kl, baseline=0.54)
            x0n, x0_wn, x1n, x2_wn = (normalize(x) for x in (x0, x0_w, x1, x2_w))
            c_f = F.leaky_relu(cost_volume(x1n, x2_wn, method="shifts"), 0.1)
            c_b = F.leaky_relu(cost_volume(x1n, x0_wn, method="shifts"), 0.1)
            context = None if prev is None else (fl, prev[1], x0n, x1n)
            key_f, key_b = (lvl, lvl) if settings["shared_cell"] else ((lvl, "f"), (lvl, "b"))
            hf = prev[2][lvl] if prev is not None else None
            hb = prev[3][lvl] if prev is not None else None
            if lvl == 0:
                in_f, in_b = torch.cat([x1n, c_f, c_b], 1), torch.cat([x1n, c_b, c_f], 1)
                xo_f, sf_f, d_f = decode(dec, lvl, in_f, None, cells, key_f, context, settings, log)
                xo_b, sf_b, d_b = decode(dec, lvl, in_b, None, cells, key_b, context, settings, log)
            else:
                in_f = torch.cat([x1n, xo_f, c_f, c_b, sf_f, -sf_b, dp], 1)
                in_b = torch.cat([x1n, xo_b, c_b, c_f, sf_b, -sf_f, dp], 1)
                xo_f, r_f, d_f = decode(dec, lvl, in_f, hf, cells, key_f, context, settings, log)
                xo_b, r_b, d_b = decode(dec, lvl, in_b, hb, cells, key_b, context, settings, log)
                sf_f, sf_b = sf_f + r_f, sf_b + r_b
            dp = torch.sigmoid((d_f + d_b) / 2.0) * 0.3
            for acc, x in zip((sfs_f, sfs_b, dps, outs_f, outs_b), (sf_f, sf_b, dp, xo_f, xo_b)):
                acc.append(x)
        refs = f0[::-1]  # image, 1/2, 1/4, ...
        ups = [[interp(x, ref) for x, ref in zip(lst[::-1], refs)] for lst in (sfs_f, sfs_b, dps)]
        outputs.append(ups)
        prev = (ups[0][0], ups[2][0], outs_f, outs_b)
    return outputs


def moving_clip(b=2, t=4, h=64, w=96):
    """A smooth pattern moving 3 px right and 2 px up per frame; a patch of new content from frame 1 on."""
    g = torch.Generator().manual_seed(0)
    base = F.avg_pool2d(torch.rand(b, 3, h + 16, w + 24, generator=g), 5, 1, 2)
    frames = torch.stack([base[:, :, 8 - 2 * i: 8 - 2 * i + h, 3 * i: 3 * i + w] for i in range(t)], 1)
    frames = (frames - frames.min()) / (frames.max() - frames.min())
    frames[:, 1:, :, 20:50, 30:80] = torch.rand(b, t - 1, 3, 30, 50, generator=g)
    return frames


@pytest.mark.parametrize(("preset", "overrides", "rejects"), [
    ("official", {}, True),
    ("mmsf", {}, False),  # the cosine test at 0.5 keeps every pixel of this clip
    ("mmsf", {"validity_threshold": 0.9}, True),
])
def test_batched_network_matches_literal_released_control_flow(preset, overrides, rejects):
    torch.manual_seed(0)
    model = build_model(preset, **overrides).eval()
    with torch.no_grad():
        for dec in model.decoders:  # modest motions so that states are splatted, not reset
            dec.sceneflow_head[-1].conv.weight.mul_(0.02)
            if dec.propagation is not None and dec.propagation.validity is not None:
                # A positive 1x1 validity weight: the released test keeps pixels at every level.
                dec.propagation.validity.conv.weight.abs_()
    settings = dict(EXPECTED[preset], threshold=overrides.get("validity_threshold", 0.5))
    frames = moving_clip()
    k = torch.tensor([[70.0, 0.0, 47.0], [0.0, 70.0, 31.0], [0.0, 0.0, 1.0]]).expand(2, 3, 3).clone()
    log = []
    with torch.no_grad():
        out = model(frames, k)
        ref = reference_forward(model, frames, k, settings, log)
    # Every propagation of every recurrent level ran (nothing reset to zeros) ...
    assert {entry["level_hw"][0] for entry in log} == {4, 8, 16} and all(entry["nonzero"] for entry in log)
    # ... and the validity test rejected some pixels at every level where it should.
    if rejects:
        assert all(entry["valid"] < 1.0 for entry in log), [entry["valid"] for entry in log]
    for step, (sf_f, sf_b, dp) in enumerate(ref):
        for s in range(4):
            torch.testing.assert_close(out.sceneflow_forward[s][:, step], sf_f[s], atol=1e-6, rtol=1e-6)
            torch.testing.assert_close(out.sceneflow_backward[s][:, step], sf_b[s], atol=1e-6, rtol=1e-6)
            torch.testing.assert_close(out.disparity[s][:, step], dp[s], atol=1e-6, rtol=1e-6)
