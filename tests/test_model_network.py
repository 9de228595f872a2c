"""The assembled networks: presets, shapes, contract checks, recurrence (mmsf.models)."""

import pytest
import torch

from mmsf.models import PRESETS, SceneFlowOutput, build_model
from mmsf.ops import cpu_kernels


@pytest.fixture(autouse=True)
def _single_thread():
    # Intra-op threads on a shared 2-core machine spin against each other (20x slower under load).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def make_inputs(b=2, t=5, h=64, w=96, seed=0):
    g = torch.Generator().manual_seed(seed)
    frames = torch.rand(b, t, 3, h, w, generator=g)
    k = torch.tensor([[0.8 * w, 0.0, w / 2], [0.0, 0.8 * w, h / 2], [0.0, 0.0, 1.0]])
    return frames, k.expand(b, 3, 3).clone()


def test_official_parameter_count_is_exact():
    model = build_model("official")
    assert sum(p.numel() for p in model.parameters()) == 7_536_920
    enc = sum(p.numel() for p in model.encoder.parameters())
    dec = [sum(p.numel() for p in d.parameters()) for d in model.decoders]
    ups = sum(p.numel() for p in model.upconvs.parameters())
    assert (enc, dec, ups) == (1_015_648, [1_561_990, 1_606_918, 1_570_054, 1_533_190], 249_120)


def test_mmsf_drops_only_the_dead_level0_lstm_and_validity_convs():
    n = sum(p.numel() for p in build_model("mmsf").parameters())
    assert n == 7_536_920 - (663_936 + 83_040 + 2) - 3 * 2


# Parameters of the released network that never receive a gradient: the level-0 LSTM, cell-init and
# validity convs exist but are never used, and the 1x1 validity conv of every level sits behind a hard
# threshold (models/modules_sceneflow.py, featprop_softsplat).
OFFICIAL_DEAD = {f"decoders.0.{m}.conv.{p}" for m in ("lstm.cell_init", "lstm.gates", "propagation.validity")
                 for p in ("weight", "bias")} | {
    f"decoders.{lvl}.propagation.validity.conv.{p}" for lvl in (1, 2, 3) for p in ("weight", "bias")}


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_runs_forward_and_backward(preset):
    torch.manual_seed(0)
    model = build_model(preset)
    with torch.no_grad():
        for dec in model.decoders:  # modest motions: states are splatted, so every path runs
            dec.sceneflow_head[-1].conv.weight.mul_(0.02)
            if dec.propagation is not None and dec.propagation.validity is not None:
                dec.propagation.validity.conv.weight.abs_()  # the released validity test keeps pixels
    two = preset == "baseline_2frame"
    frames, k = make_inputs(b=2, t=3 if two else 4)
    out = model(frames, k)
    assert isinstance(out, SceneFlowOutput) and out.num_scales == 4
    steps = 2 if two else 2  # T-1 pairs for 2-frame (T=3), T-2 triplets otherwise (T=4)
    sizes = [(64, 96), (32, 48), (16, 24), (8, 12)]
    for s, (h, w) in enumerate(sizes):
        assert out.disparity[s].shape == (2, steps, 1, h, w)
        assert out.sceneflow_forward[s].shape == (2, steps, 3, h, w)
        assert out.sceneflow_backward[s].shape == (2, steps, 3, h, w)
        assert out.disparity[s].min() >= 0.0 and out.disparity[s].max() <= 0.3
    assert (out.disparity_next is not None) == two
    loss = sum(x.square().mean() for x in out.disparity + out.sceneflow_forward + out.sceneflow_backward)
    loss.backward()
    dead = {name for name, p in model.named_parameters()
            if p.grad is None or not torch.isfinite(p.grad).all() or not p.grad.abs().max() > 0}
    assert dead == (OFFICIAL_DEAD if preset == "official" else set())
    assert model.spec == {"preset": preset, "overrides": {}}


@pytest.mark.parametrize("hw", [(64, 96), (70, 100), (33, 65)])
def test_output_sizes_for_any_input_size(hw):
    model = build_model("mmsf").eval()
    frames, k = make_inputs(b=1, t=3, h=hw[0], w=hw[1])
    with torch.no_grad():
        out = model(frames, k)
    h, w = hw
    half = ((h + 1) // 2, (w + 1) // 2)
    quarter = ((half[0] + 1) // 2, (half[1] + 1) // 2)
    eighth = ((quarter[0] + 1) // 2, (quarter[1] + 1) // 2)
    assert [tuple(d.shape[-2:]) for d in out.disparity] == [(h, w), half, quarter, eighth]
    assert all(torch.isfinite(s).all() for s in out.sceneflow_forward)


def test_input_contract_errors():
    model = build_model("mmsf")
    frames, k = make_inputs(b=1, t=3)
    with pytest.raises(ValueError, match=r"\(B, T, 3, H, W\)"):
        model(frames[0], k)
    with pytest.raises(ValueError, match="T >= 3"):
        model(frames[:, :2], k)
    with pytest.raises(ValueError, match="intrinsics"):
        model(frames, k[0])
    with pytest.raises(ValueError, match="at least 32"):
        model(frames[..., :16, :], k)
    with pytest.raises(ValueError, match="T >= 2"):
        build_model("baseline_2frame")(frames[:, :1], k)
    with pytest.raises(ValueError, match="unknown model preset"):
        build_model("nope")
    with pytest.raises(ValueError, match="unknown model option"):
        build_model("mmsf", hidden=3)


def test_recurrence_carries_information_across_triplets():
    frames, k = make_inputs(b=1, t=4)
    changed = frames.clone()
    changed[:, 0] = torch.rand_like(changed[:, 0])  # frame 0 only enters the first triplet
    for preset, depends in (("mmsf", True), ("lstm_no_warp", True), ("three_frame_no_lstm", False)):
        torch.manual_seed(0)
        model = build_model(preset).eval()
        with torch.no_grad():
            for dec in model.decoders:  # modest motions, so that states are splatted rather than reset
                dec.sceneflow_head[-1].conv.weight.mul_(0.02)
            a = model(frames, k).disparity[0][:, 1]
            b = model(changed, k).disparity[0][:, 1]
        assert (not torch.allclose(a, b)) == depends, preset


def test_two_frame_pairs_and_overrides_recorded():
    torch.manual_seed(0)
    model = build_model("baseline_2frame", baseline=0.5).eval()
    frames, k = make_inputs(b=1, t=2)
    with torch.no_grad():
        out = model(frames, k)
        swapped = model(frames.flip(1), k)
    assert out.disparity[0].shape == (1, 1, 1, 64, 96) and out.disparity_next[0].shape == (1, 1, 1, 64, 96)
    # Forward and backward passes share the decoder: swapping the frames swaps the roles exactly.
    torch.testing.assert_close(swapped.disparity[0], out.disparity_next[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(swapped.sceneflow_forward[0], out.sceneflow_backward[0], atol=1e-5, rtol=1e-5)
    assert model.spec == {"preset": "baseline_2frame", "overrides": {"baseline": 0.5}}


def test_bfloat16_autocast_and_channels_last():
    torch.manual_seed(0)
    model = build_model("mmsf").eval()
    frames, k = make_inputs(b=1, t=4)
    # The torch forms (the CPU inference kernels' bf16 arithmetic is bounded in test_cpu_kernels.py).
    with torch.no_grad(), cpu_kernels.switched(False):
        ref = model(frames, k)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(frames, k)
        cl = model.to(memory_format=torch.channels_last)(frames, k)
    assert all(torch.isfinite(d.float()).all() for d in low.disparity + low.sceneflow_forward)
    # Measured (CPU, this seed): mean |bf16 - fp32| 4.8e-4 on the disparity (a constant map at the mean
    # would be 1.9e-2 off) and 1.5 % of the mean |scene flow|; channels_last differs by float rounding
    # only (7e-7 disparity, 2e-5 m of 3.2 m scene flow).
    assert (low.disparity[0].float() - ref.disparity[0]).abs().mean() < 2e-3
    sf_err = (low.sceneflow_forward[0].float() - ref.sceneflow_forward[0]).abs().mean()
    assert sf_err < 0.05 * ref.sceneflow_forward[0].abs().mean()
    torch.testing.assert_close(cl.disparity[0], ref.disparity[0], atol=1e-5, rtol=0.0)
    torch.testing.assert_close(cl.sceneflow_forward[0], ref.sceneflow_forward[0], atol=1e-4, rtol=1e-5)


class RecordingDecoder(torch.nn.Module):
    """Stands in for a level decoder: records the (h, c) it receives, returns a recognisable cell."""

    recurrent = True

    def __init__(self):
        super().__init__()
        self.calls = []

    def forward(self, x, state=None):
        self.calls.append(state)
        cell = torch.full_like(x[:, :1], 100.0 + len(self.calls))
        return x[:, :1], x[:, :3], x[:, :1], cell


def test_cell_state_order_released_quirk_vs_per_direction():
    from mmsf.models.network import _LevelState
    from mmsf.models.warping import Alignment

    def const(*values):
        return torch.cat([torch.full((1, 1, 2, 2), v) for v in values])

    prev = _LevelState(hidden=const(1.0, 2.0), cell=const(3.0, 4.0))  # (forward; backward)
    x = torch.zeros(2, 4, 2, 2)
    official, dec = build_model("official"), RecordingDecoder()
    official._decode_pair(dec, x, Alignment(mode="none"), prev)
    (h1, c1), (h2, c2) = dec.calls
    # Forward call: own hidden state, the *backward* cell of t-1; backward call: the new forward cell.
    assert h1.unique().tolist() == [1.0] and c1.unique().tolist() == [4.0]
    assert h2.unique().tolist() == [2.0] and c2.unique().tolist() == [101.0]
    fixed, dec = build_model("mmsf"), RecordingDecoder()
    fixed._decode_pair(dec, x, Alignment(mode="none"), prev)
    ((h, c),) = dec.calls  # both directions in one batched call, each with its own cell
    assert h[:, 0, 0, 0].tolist() == [1.0, 2.0] and c[:, 0, 0, 0].tolist() == [3.0, 4.0]


def test_estimates_are_float32_under_autocast():
    model = build_model("lstm_backward_warp").eval()
    frames, k = make_inputs(b=1, t=3)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(frames, k)
    maps = out.disparity + out.sceneflow_forward + out.sceneflow_backward
    assert {x.dtype for x in maps} == {torch.float32}


def test_sceneflow_init_scale_scales_only_the_scene_flow_output_layers():
    torch.manual_seed(0)
    plain = build_model("mmsf")
    torch.manual_seed(0)
    scaled = build_model("mmsf", sceneflow_init_scale=0.1)
    heads = {f"decoders.{i}.sceneflow_head.{len(d.sceneflow_head) - 1}.conv.weight"
             for i, d in enumerate(plain.decoders)}
    ref, new = plain.state_dict(), scaled.state_dict()
    for key in ref:
        if key in heads:
            assert torch.allclose(new[key], 0.1 * ref[key])
        else:
            assert torch.equal(new[key], ref[key]), key
    frames, k = torch.rand(1, 3, 3, 64, 64), torch.tensor([[[60.0, 0, 32], [0, 60, 32], [0, 0, 1]]])
    with torch.no_grad():
        sf_plain = plain(frames, k).sceneflow_forward[0].abs().mean()
        sf_scaled = scaled(frames, k).sceneflow_forward[0].abs().mean()
    assert sf_scaled < 0.5 * sf_plain  # the untrained scene flow starts smaller
    assert scaled.spec["overrides"] == {"sceneflow_init_scale": 0.1}
    with pytest.raises(ValueError, match="sceneflow_init_scale must be a finite number > 0"):
        build_model("mmsf", sceneflow_init_scale=0.0)
