"""The CUDA paths, checked against the CPU: fp32 forward/backward, bf16 autocast, channels_last, the
uint8 -> device normalisation, a short training run, CUDA checkpoints read on the CPU, torchrun and nccl.

Marked ``cuda`` and skipped where ``torch.cuda.is_available()`` is False (CI); ``gpu_check/gpu_check.py``
runs them on a GPU machine (``pytest -m cuda``).

Tolerances. Outputs are compared by the relative error of the whole tensor, ||a - b|| / ||b||. The CPU
alone shows how much rounding moves them: contiguous vs channels_last on the CPU (other summation orders)
gives 6e-6 on every output and 4e-3 on the gradient of a fixed random projection of the outputs (the
splat and sampling kernels are piecewise linear, so a rounding-level shift of a coordinate across a
pixel boundary changes a gradient entry by O(1)); the bounds below leave 15-20x room for CUDA's kernels.
TF32 is turned off for the fp32 comparisons (with it cuDNN convolutions round inputs to 10 bits).
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn
from train_fixtures import read_log, run_command, tiny_selfsup_config, write_kitti_shards, write_raw_shards

from mmsf.config import load_config
from mmsf.data.loading.batch import ClipBatch
from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import make_loader
from mmsf.data.shards.index import shard_urls
from mmsf.models import build_model, load_checkpoint, read_checkpoint
from mmsf.training.config import ExperimentConfig
from mmsf.training.self_supervised import SelfSupStep

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(),
                       reason="needs a CUDA GPU (torch.cuda.is_available() is False)"),
]

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
KITTI_RECIPE = ROOT / "configs" / "experiments" / "kitti_selfsup.yaml"
H, W = 64, 192  # the full network at a small size: every level keeps >= 2 pixels
OUTPUT_TOL = 1e-4  # CPU layouts differ by 6e-6
LOSS_TOL = 1e-4
GRAD_TOL = 5e-2  # CPU layouts differ by 4e-3 (all parameters), 7e-3 (worst parameter)
BF16_TOL = 0.05
GPU = torch.device("cuda")


@pytest.fixture
def no_tf32():
    flags = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = flags


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def random_clip(height: int = H, width: int = W, *, seed: int = 0) -> ClipBatch:
    gen = torch.Generator().manual_seed(seed)
    k = torch.tensor([[[0.87 * width, 0.0, width / 2], [0.0, 2.8 * height, height / 2], [0.0, 0.0, 1.0]]])
    return ClipBatch(
        left=torch.rand((1, 5, 3, height, width), generator=gen),
        right=torch.rand((1, 5, 3, height, width), generator=gen),
        k_left=k,
        k_right=k.clone(),
        baseline=torch.tensor([0.54]),
        keys=["random"],
    )


def outputs(out) -> list[torch.Tensor]:
    return [*out.disparity, *out.sceneflow_forward, *out.sceneflow_backward]


def projected_backward(model: nn.Module, batch: ClipBatch) -> tuple[list[torch.Tensor], dict]:
    """(outputs, parameter gradients) of a fixed random projection of every output: a smooth scalar, so
    the gradients compare the network's backward alone (the training loss has kinks, see the module doc)."""
    model.zero_grad(set_to_none=True)
    outs = outputs(model(batch.left, batch.k_left))
    gen = torch.Generator().manual_seed(7)
    weights = [torch.randn(t.shape, generator=gen).to(t.device) for t in outs]
    sum((t.float() * w).sum() for t, w in zip(outs, weights)).backward()
    grads = {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}
    return [t.detach() for t in outs], grads


def all_grads(grads: dict) -> torch.Tensor:
    return torch.cat([g.double().cpu().flatten() for _, g in sorted(grads.items())])


@pytest.fixture(scope="module")
def recipe() -> ExperimentConfig:
    return load_config(KITTI_RECIPE, ExperimentConfig)


@pytest.fixture(scope="module")
def cpu_model() -> nn.Module:
    torch.manual_seed(0)
    return build_model("mmsf")


def test_fp32_forward_backward_match_cpu(cpu_model, recipe, no_tf32):
    batch = random_clip()
    cpu_outs, cpu_grads = projected_backward(cpu_model, batch)
    gpu_model = copy.deepcopy(cpu_model).to(GPU)
    gpu_outs, gpu_grads = projected_backward(gpu_model, batch.to(GPU))
    for i, (a, b) in enumerate(zip(gpu_outs, cpu_outs)):
        assert a.device == GPU and torch.isfinite(a).all()
        assert rel(a, b) <= OUTPUT_TOL, f"output {i}: CUDA vs CPU relative error {rel(a, b):.2e}"
    assert cpu_grads.keys() == gpu_grads.keys()
    assert torch.isfinite(all_grads(gpu_grads)).all()
    error = rel(all_grads(gpu_grads), all_grads(cpu_grads))
    assert error <= GRAD_TOL, f"gradients: CUDA vs CPU relative error {error:.2e}"

    # the training loss (fp32, no autocast) on both devices: same value and parts
    cpu_total, cpu_parts, _ = SelfSupStep(cpu_model, loss_config=recipe.loss, amp=False)(batch, False)
    gpu_step = SelfSupStep(gpu_model, loss_config=recipe.loss, amp=False)
    gpu_total, gpu_parts, _ = gpu_step(batch.to(GPU), False)
    assert gpu_total.device == GPU
    for name in cpu_parts:
        a, b = float(gpu_parts[name]), float(cpu_parts[name])
        assert abs(a - b) <= LOSS_TOL * max(abs(b), 1e-3), f"loss part {name}: CUDA {a} vs CPU {b}"
    gpu_total.backward()
    assert all(torch.isfinite(p.grad).all() for p in gpu_model.parameters() if p.grad is not None)


def test_bf16_autocast_finite_and_close(cpu_model, recipe, no_tf32):
    """The trainer's CUDA setting (bf16 autocast + channels_last) against fp32 on the same GPU."""
    batch = random_clip(seed=1).to(GPU)
    fp32 = copy.deepcopy(cpu_model).to(GPU)
    fast = copy.deepcopy(cpu_model).to(GPU).to(memory_format=torch.channels_last)
    with torch.no_grad():
        ref = outputs(fp32(batch.left, batch.k_left))
        with torch.autocast(GPU.type, dtype=torch.bfloat16):
            low = outputs(fast(batch.left, batch.k_left))
    for i, (a, b) in enumerate(zip(low, ref)):
        assert a.dtype == torch.float32, f"output {i} left autocast as {a.dtype} (estimates stay float32)"
        assert torch.isfinite(a).all(), f"output {i}: non-finite values under bf16 autocast"
        assert rel(a, b) <= BF16_TOL, f"output {i}: bf16 vs fp32 relative error {rel(a, b):.3f}"

    step_fp32 = SelfSupStep(fp32, loss_config=recipe.loss, amp=False)
    step_bf16 = SelfSupStep(fast, loss_config=recipe.loss, amp=True)
    total32, _, _ = step_fp32(batch, False)
    total16, _, _ = step_bf16(batch, False)
    assert torch.isfinite(total16) and total16.dtype == torch.float32
    assert abs(float(total16.detach()) - float(total32)) <= BF16_TOL * abs(float(total32))
    total16.backward()
    grads = [p.grad for p in fast.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_channels_last_equals_contiguous(cpu_model, no_tf32):
    batch = random_clip(seed=2).to(GPU)
    plain = copy.deepcopy(cpu_model).to(GPU)
    last = copy.deepcopy(cpu_model).to(GPU).to(memory_format=torch.channels_last)
    seen: list[bool] = []
    hooks = [m.register_forward_pre_hook(lambda _m, x: seen.append(x[0].is_contiguous(
        memory_format=torch.channels_last))) for m in last.modules() if isinstance(m, nn.Conv2d)]
    try:
        outs_last, grads_last = projected_backward(last, batch)
    finally:
        for h in hooks:
            h.remove()
    outs_plain, grads_plain = projected_backward(plain, batch)
    for i, (a, b) in enumerate(zip(outs_last, outs_plain)):
        assert rel(a, b) <= OUTPUT_TOL, f"output {i}: channels_last vs contiguous {rel(a, b):.2e}"
    error = rel(all_grads(grads_last), all_grads(grads_plain))
    assert error <= GRAD_TOL, f"gradients: channels_last vs contiguous {error:.2e}"
    # the layout survives the network: on the CPU 129 of 136 conv calls get channels_last inputs (the
    # others read the 3-channel image or a 1-row cost volume, where both layouts coincide or torch picks)
    assert sum(seen) >= 0.9 * len(seen), f"only {sum(seen)} of {len(seen)} conv inputs are channels_last"


def test_normalised_on_device_equals_cpu_float(tmp_path):
    shards = write_raw_shards(tmp_path / "shards", num_clips=4, num_shards=2)
    common = dict(height=32, width=96, frames=5, augment=True, photometric_p=1.0, seed=3, num_workers=0)
    uint8 = list(make_loader(shard_urls(shards), LoaderConfig(output="uint8", **common)))
    floats = list(make_loader(shard_urls(shards), LoaderConfig(output="float32", **common)))
    assert len(uint8) == len(floats) == 4
    for u, f in zip(uint8, floats):
        assert u.left.dtype == torch.uint8 and u.tables is not None and f.tables is None
        on_gpu = u.to(GPU).normalised()
        assert on_gpu.left.device == GPU and on_gpu.tables is None
        assert on_gpu.left.dtype == torch.float32
        assert torch.equal(on_gpu.left.cpu(), f.left) and torch.equal(on_gpu.right.cpu(), f.right)
        assert torch.equal(on_gpu.k_left.cpu(), f.k_left) and torch.equal(on_gpu.baseline.cpu(), f.baseline)


@pytest.fixture(scope="module")
def cuda_run(tmp_path_factory):
    """20 steps of the tiny recipe on CUDA (bf16 autocast and channels_last by default there), of 24."""
    tmp = tmp_path_factory.mktemp("cuda_run")
    train = write_raw_shards(tmp / "train", num_clips=8, num_shards=2)
    config = tiny_selfsup_config(tmp / "exp.yaml", total_steps=24, milestones=(22,), ckpt_interval=10,
                                 val_interval=0, detach_steps=0, image_every=0)
    out = tmp / "run"
    args = ["--config", str(config), "--out", str(out), "--train-shards", str(train)]
    assert run_command("train", [*args, "--device", "cuda", "--max-steps", "20"]) == 0
    return out, args


def test_training_on_cuda_lowers_loss(cuda_run):
    out, _ = cuda_run
    log = read_log(out / "train_log.jsonl")
    assert log[0]["event"] == "start" and log[0]["device"].startswith("cuda")
    losses = [r["total"] for r in log if r["event"] == "train"]
    assert len(losses) == 20 and all(map(torch.isfinite, torch.tensor(losses)))
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < first, f"20 CUDA steps did not lower the loss: first five {first:.3f}, last five {last:.3f}"
    assert read_checkpoint(out / "final.ckpt")["step"] == 20


def test_cuda_checkpoint_loads_and_resumes_on_cpu(cuda_run, tmp_path, no_tf32):
    out, args = cuda_run
    payload = read_checkpoint(out / "final.ckpt")  # map_location defaults to the CPU
    assert all(t.device.type == "cpu" for t in payload["state_dict"].values())
    on_cpu = load_checkpoint(out / "final.ckpt").eval()
    on_gpu = load_checkpoint(out / "final.ckpt", map_location=GPU).eval()
    batch = random_clip(32, 96, seed=4)
    with torch.no_grad():
        a = outputs(on_cpu(batch.left, batch.k_left))
        b = outputs(on_gpu(batch.left.to(GPU), batch.k_left.to(GPU)))
    for i, (x, y) in enumerate(zip(b, a)):
        assert rel(x, y) <= OUTPUT_TOL, f"output {i}: CUDA-written checkpoint, GPU vs CPU {rel(x, y):.2e}"

    # the training checkpoint (CUDA optimizer state and RNG) resumes on the CPU: steps 21..24
    resumed = tmp_path / "resumed"
    shutil.copytree(out, resumed)
    args = [*args]
    args[args.index("--out") + 1] = str(resumed)
    assert run_command("train", [*args, "--device", "cpu", "--resume"]) == 0
    log = read_log(resumed / "train_log.jsonl")
    resume = [r for r in log if r["event"] == "resume"]
    assert len(resume) == 1 and resume[0]["step"] == 20 and resume[0]["device"] == "cpu"
    assert [r["step"] for r in log if r["event"] == "train"][-4:] == [21, 22, 23, 24]
    assert read_checkpoint(resumed / "final.ckpt")["step"] == 24


def test_evaluate_on_cuda_matches_cpu(cuda_run, tmp_path, no_tf32):
    """``mmsf evaluate --device cuda`` (flip post-processing, devkit metrics, synchronised runtime)."""
    out, _ = cuda_run
    data = write_kitti_shards(tmp_path / "kitti", ids=[0, 1], num_shards=1)
    metrics = {}
    for key, device in (("gpu", GPU.type), ("cpu", "cpu")):
        path = tmp_path / f"metrics_{key}.json"
        argv = ["--checkpoint", str(out / "final.ckpt"), "--data", str(data), "--device", device, "--quiet",
                "--out", str(path), "--runtime-repeats", "2"]
        assert run_command("evaluate", argv) == 0
        metrics[key] = json.loads(path.read_text())
    gpu, cpu = metrics["gpu"], metrics["cpu"]
    assert gpu["num_images"] == cpu["num_images"] == 2
    assert gpu["runtime"]["device_name"] == torch.cuda.get_device_name(0)
    assert cpu["runtime"]["device_name"] == "cpu"
    assert gpu["runtime"]["per_time_step_s"] > 0
    for metric in ("D1", "D2", "Fl", "SF"):  # percentages of 2 x 32 x 96 pixels: a flipped pixel is 0.03
        assert abs(gpu["occ"][metric]["all"] - cpu["occ"][metric]["all"]) <= 0.5, metric
    assert abs(gpu["EPE"]["occ"] - cpu["EPE"]["occ"]) <= 1e-3 * max(cpu["EPE"]["occ"], 1.0)


def _torchrun(args: list[str], *, cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    """``torchrun --standalone --nproc-per-node 1 ARGS`` (as ``python -m torch.distributed.run``)."""
    path = os.pathsep.join([str(ROOT), str(TESTS), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
                           "1", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def _tiny_run(tmp_path: Path, steps: int) -> tuple[Path, Path, Path]:
    train = write_raw_shards(tmp_path / "train", num_clips=8, num_shards=2)
    val = write_raw_shards(tmp_path / "val", num_clips=2, num_shards=1, offset=50)
    config = tiny_selfsup_config(tmp_path / "exp.yaml", total_steps=steps, milestones=(steps - 1,),
                                 ckpt_interval=2, val_interval=steps, detach_steps=1, image_every=2)
    return train, val, config


def test_torchrun_one_gpu(tmp_path):
    """What the workflow runs with train.gpus set: ``torchrun ... -m mmsf train`` on the GPU of LOCAL_RANK."""
    train, val, config = _tiny_run(tmp_path, 3)
    out = tmp_path / "run"
    result = _torchrun(["-m", "mmsf", "train", "--config", str(config), "--out", str(out), "--train-shards",
                        str(train), "--val-shards", str(val), "--device", "cuda"], cwd=ROOT)
    assert result.returncode == 0, result.stderr[-3000:]
    log = read_log(out / "train_log.jsonl")
    assert log[0]["device"] == "cuda:0" and log[0]["world_size"] == 1
    assert read_checkpoint(out / "final.ckpt")["step"] == 3


NCCL_ENTRY = """
import sys
from pathlib import Path

import torch
import torch.distributed as dist

from mmsf.config import load_config
from mmsf.training.config import ExperimentConfig
from mmsf.training.distributed import DistInfo, all_gather_objects, all_reduce_sum, barrier, init_distributed
from mmsf.training.self_supervised import train


class OneRankGroup(DistInfo):
    # One GPU cannot hold two nccl ranks, so the trainer's distributed path (DDP, the collectives) runs in
    # a process group of one: init_distributed makes none for WORLD_SIZE=1.
    @property
    def distributed(self):
        return True


info = init_distributed(device_choice="cuda")
assert not dist.is_initialized() and torch.cuda.current_device() == info.device.index
dist.init_process_group(backend="nccl", rank=0, world_size=1, device_id=info.device)
info = OneRankGroup(rank=info.rank, local_rank=info.local_rank, world_size=1, device=info.device)
assert dist.get_backend() == "nccl"
assert all_reduce_sum({"a": 1.5, "b": 2.0}, info=info) == {"a": 1.5, "b": 2.0}
assert all_gather_objects({"x": [1, 2]}, info=info) == [{"x": [1, 2]}]
barrier(info)
config, out, train_shards, val_shards = sys.argv[1:5]
train(config=load_config(Path(config), ExperimentConfig), out_dir=Path(out), train_shards=Path(train_shards),
      val_shards=Path(val_shards), info=info)
dist.destroy_process_group()
"""


def test_nccl_process_group_trains(tmp_path):
    """DDP over an nccl group under torchrun: the trainer's collectives, barrier and validation reduce."""
    train, val, config = _tiny_run(tmp_path, 3)
    entry = tmp_path / "nccl_entry.py"
    entry.write_text(NCCL_ENTRY)
    out = tmp_path / "run"
    result = _torchrun([str(entry), str(config), str(out), str(train), str(val)], cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    log = read_log(out / "train_log.jsonl")
    assert [r["step"] for r in log if r["event"] == "train"] == [1, 2, 3]
    assert len([r for r in log if r["event"] == "val"]) == 1
    assert read_checkpoint(out / "final.ckpt")["step"] == 3
