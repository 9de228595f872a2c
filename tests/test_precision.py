"""``mmsf.utils.precision``: the CPU's bf16 support, what ``auto`` picks, and the network under bf16 against
float32 on rendered synthetic frames (bounds below; skipped on CPUs without native bf16)."""

from __future__ import annotations

import argparse

import cv2
import h5py
import pytest
import torch
import torch.nn.functional as F

from mmsf.commands import infer
from mmsf.models import build_model
from mmsf.models.checkpoint import save_checkpoint
from mmsf.synth.render import render_image
from mmsf.synth.scene import make_drive_scene
from mmsf.training.config import RunConfig
from mmsf.training.fit import resolve_flags
from mmsf.utils import precision
from mmsf.utils.precision import resolve_precision, with_precision

CPU = torch.device("cpu")
NATIVE = precision.cpu_supports_bf16()
needs_bf16 = pytest.mark.skipif(not NATIVE, reason="this CPU has no native bf16 (avx512_bf16 / amx_bf16)")
HW = (64, 208)
FRAMES = 5


def test_cpu_flags_from_a_cpuinfo_file(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx512f avx512_bf16\n\n"
                    "processor\t: 1\nflags\t: fpu\n")
    assert precision.cpu_flags(info) == {"fpu", "sse2", "avx512f", "avx512_bf16"}
    assert precision.cpu_supports_bf16(info) == torch.backends.mkldnn.is_available()
    info.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx512f\n")
    assert not precision.cpu_supports_bf16(info)
    assert precision.cpu_flags(tmp_path / "missing") == frozenset()


def test_resolve_precision_choices():
    for task in ("inference", "training"):
        assert resolve_precision("fp32", CPU, task=task) == "fp32"
        assert resolve_precision("bf16", CPU, task=task) == "bf16"
    for task, bf16 in precision.AUTO_BF16_CPU.items():
        assert resolve_precision("auto", CPU, task=task) == ("bf16" if NATIVE and bf16 else "fp32")
    # a CPU with native bf16 trains in bf16 unless the experiment asks for float32 (run.amp: false)
    assert precision.AUTO_BF16_CPU["training"]
    with pytest.raises(ValueError, match="precision"):
        resolve_precision("fp16", CPU, task="inference")
    with pytest.raises(ValueError, match="task"):
        resolve_precision("auto", CPU, task="export")


def test_run_amp_keeps_its_meaning():
    assert resolve_flags(RunConfig(), CPU) == (NATIVE, False)  # unset: bf16 where the CPU has it natively
    assert resolve_flags(RunConfig(amp=True), CPU)[0] is True
    assert resolve_flags(RunConfig(amp=False), CPU)[0] is False


@pytest.fixture(scope="module")
def clip():
    scene = make_drive_scene(seed=3, drive_index=1, num_frames=FRAMES, anchor_frames=(2,), height=HW[0],
                             width=HW[1])
    images = [render_image(scene, i, right=False) for i in range(FRAMES)]
    frames = torch.stack([torch.from_numpy(im).permute(2, 0, 1).float() / 255 for im in images])[None]
    k = torch.as_tensor(scene.k, dtype=torch.float32)[None]
    return scene, images, frames, k


def _mean_rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().mean() / b.abs().mean())


@needs_bf16
def test_bf16_network_against_fp32_on_rendered_frames(clip):
    """Random-init ``mmsf`` network, 64x208, 5 frames: the forward and stream steps under bf16 give float32
    outputs near fp32's. Measured (AMD EPYC with avx512_bf16, init seeds 0-2): mean relative error at the
    finest scale 0.2-0.9 % (disparity) and 1.6-3.4 % (scene flow); bounds 2 % and 10 %."""
    _, _, frames, k = clip
    torch.manual_seed(0)
    model = build_model("mmsf").eval()
    with torch.inference_mode():
        ref = model(frames, k)
        low_model = with_precision(build_model("mmsf").eval(), CPU, "bf16")
        low_model.load_state_dict(model.state_dict())
        low = low_model(frames, k)
        state, streamed = None, []
        for t in range(FRAMES):
            out, state = low_model.stream_step(frames[:, t], k, state)
            if out is not None:
                streamed.append(out.disparity[0][:, 0])
    assert low_model.precision == "bf16"
    for name in ("disparity", "sceneflow_forward", "sceneflow_backward"):
        for a in getattr(low, name):
            assert a.dtype == torch.float32 and torch.isfinite(a).all(), name
    assert _mean_rel(low.disparity[0], ref.disparity[0]) < 0.02
    assert _mean_rel(low.sceneflow_forward[0], ref.sceneflow_forward[0]) < 0.10
    assert _mean_rel(low.sceneflow_backward[0], ref.sceneflow_backward[0]) < 0.10
    assert _mean_rel(torch.stack(streamed, 1), ref.disparity[0]) < 0.02


def test_with_precision_fp32_leaves_the_model_alone(clip):
    _, _, frames, k = clip
    torch.manual_seed(0)
    model = build_model("mmsf").eval()
    with torch.inference_mode():
        ref = model(frames[:, :3], k)
        same = with_precision(model, CPU, "fp32")(frames[:, :3], k)
    assert model.precision == "fp32" and "forward" not in vars(model)
    assert torch.equal(same.disparity[0], ref.disparity[0])
    with pytest.raises(ValueError, match="fp32 or bf16"):
        with_precision(model, CPU, "fp16")


@needs_bf16
@pytest.mark.parametrize("choice", ["bf16", "fp32"])
def test_infer_records_its_precision(clip, tmp_path, choice):
    scene, images, _, _ = clip
    seq = tmp_path / "seq"
    seq.mkdir()
    for i, image in enumerate(images):
        assert cv2.imwrite(str(seq / f"{i:06d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    torch.manual_seed(0)
    model = build_model("mmsf").eval()
    ckpt = tmp_path / "model.ckpt"
    save_checkpoint(ckpt, model=model, extra={"config": {"val_data": {"height": HW[0], "width": HW[1]}}})
    k = scene.k
    parser = argparse.ArgumentParser()
    infer.add_arguments(parser)
    args = parser.parse_args(["--checkpoint", str(ckpt), "--images", str(seq), "--out", str(tmp_path / "o"),
                              "--device", "cpu", "--intrinsics", f"{k[0, 0]},{k[1, 1]},{k[0, 2]},{k[1, 2]}",
                              "--mode", "window", "--no-flip-pp", "--quiet", "--precision", choice])
    assert infer.run(args) == 0
    with h5py.File(tmp_path / "o" / "predictions.h5", "r") as f:
        assert f.attrs["precision"] == choice
        disp = torch.from_numpy(f["disparity"][:])
    frames = torch.stack([torch.from_numpy(im).permute(2, 0, 1).float() / 255 for im in images])[None]
    with torch.inference_mode():
        ref = model(frames, torch.as_tensor(k, dtype=torch.float32)[None]).disparity[0][0, -1:] * HW[1]
    ref = F.interpolate(ref, size=HW, mode="bilinear", align_corners=True)[:, 0]
    assert _mean_rel(disp, ref) < (1e-5 if choice == "fp32" else 0.02)
