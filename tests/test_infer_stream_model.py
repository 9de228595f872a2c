"""The model's streaming API: stream steps reproduce ``forward`` on a clip exactly."""

from __future__ import annotations

import pytest
import torch

from mmsf.models import build_model

TINY = dict(encoder_channels=(8, 8, 8, 8, 8), trunk_channels=(8, 8, 8), head_channels=(8, 8),
            max_displacement=1)


def _clip(t=5, hw=(64, 96), seed=0):
    g = torch.Generator().manual_seed(seed)
    frames = torch.rand(1, t, 3, *hw, generator=g)
    k = torch.tensor([[[80.0, 0, hw[1] / 2], [0, 80.0, hw[0] / 2], [0, 0, 1]]])
    return frames, k


def _stream(model, frames, k, resets=(), *, batched_encoder=True):
    """Stream the clip's frames; with ``batched_encoder`` the features come from one encoder pass over the
    clip (as forward computes them), else each frame is encoded on its own."""
    state, outs = None, []
    encoded = model.encode_frames(frames, k) if batched_encoder else list(frames.unbind(1))
    for t, frame in enumerate(encoded):
        out, state = model.stream_step(frame, k, state, reset=t in resets)
        assert (out is None) == (t < 2)
        if out is not None:
            outs.append(out)
    return outs, state


@pytest.mark.parametrize("preset", ["mmsf", "official", "three_frame_no_lstm"])
def test_stream_steps_equal_forward_bit_for_bit(preset):
    torch.manual_seed(0)
    model = build_model(preset, **TINY).eval()
    frames, k = _clip()
    with torch.inference_mode():
        ref = model(frames, k)
        outs, state = _stream(model, frames, k)
    assert len(outs) == 3 and state.steps == 3
    for s in range(ref.num_scales):
        for name in ("disparity", "sceneflow_forward", "sceneflow_backward"):
            got = torch.cat([getattr(o, name)[s] for o in outs], dim=1)
            assert torch.equal(got, getattr(ref, name)[s]), (preset, name, s)


def test_frame_by_frame_encoding_matches_forward_to_float32_rounding():
    torch.manual_seed(0)
    model = build_model("mmsf", **TINY).eval()
    frames, k = _clip(seed=2)
    with torch.inference_mode():
        ref = model(frames, k)
        outs, _ = _stream(model, frames, k, batched_encoder=False)
    got = torch.cat([o.sceneflow_forward[0] for o in outs], dim=1)
    torch.testing.assert_close(got, ref.sceneflow_forward[0], rtol=1e-3, atol=1e-3)
    got = torch.cat([o.disparity[0] for o in outs], dim=1)
    torch.testing.assert_close(got, ref.disparity[0], rtol=1e-3, atol=1e-5)


def test_reset_starts_a_fresh_clip_and_state_guards_the_stream():
    torch.manual_seed(0)
    model = build_model("mmsf", **TINY).eval()
    frames, k = _clip(t=6, seed=1)
    with torch.inference_mode():
        outs, state = _stream(model, frames, k, resets=(4,))
        fresh = model(frames[:, 2:6], k)  # a clip starting at the reset: triplets (2,3,4), (3,4,5)
        carried = model(frames, k)
    for name in ("disparity", "sceneflow_forward"):
        assert torch.equal(getattr(outs[2], name)[0][:, 0], getattr(fresh, name)[0][:, 0])
        assert torch.equal(getattr(outs[3], name)[0][:, 0], getattr(fresh, name)[0][:, 1])
        assert torch.equal(getattr(outs[1], name)[0][:, 0], getattr(carried, name)[0][:, 1])
        # without the reset the recurrent state changes the result
        assert not torch.equal(getattr(outs[2], name)[0][:, 0], getattr(carried, name)[0][:, 2])
    with pytest.raises(ValueError, match="differ from the stream"):
        model.stream_step(frames[:, 0, :, :32], k, state)
    with pytest.raises(ValueError, match="differ from the stream"):
        model.stream_step(frames[:, 0], k * 2, state)
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        model.stream_step(frames, k)
