"""The measured sections of the GPU check (gpu_check.py runs each in a child process): the network
forward, the training step, the loader feeding it, torch.compile; the GPU and CPU modes they run in."""

from __future__ import annotations

import dataclasses
import os
import resource
import statistics
import tempfile
import time
from pathlib import Path

import torch

from mmsf.utils.io import atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "configs" / "experiments" / "kitti_selfsup.yaml"
SECTIONS = ("tests", "forward", "train", "loader", "compiled")
GB = 1e9


@dataclasses.dataclass(frozen=True)
class Mode:
    """What one run measures: the GPU at the recipe's size, or the CPU at a tiny one (a smoke run)."""

    name: str  # "cuda" or "cpu"
    height: int
    width: int
    warmup: int
    repeats: int  # timed forwards / steps
    loader_samples: int
    loader_workers: int | None  # None: the recipe's
    compile_backend: str
    compile_dtypes: tuple[str, ...]
    model_overrides: dict | None = None  # None: the recipe's network

    @property
    def device(self) -> torch.device:
        return torch.device("cuda" if self.name == "cuda" else "cpu")


CUDA_MODE = Mode("cuda", 256, 832, warmup=3, repeats=20, loader_samples=60, loader_workers=None,
                 compile_backend="inductor", compile_dtypes=("bf16", "fp32"))
# The CPU smoke run: the channel widths of the training tests' tiny network (tests/train_fixtures.py).
CPU_MODE = Mode("cpu", 32, 96, warmup=1, repeats=2, loader_samples=3, loader_workers=2,
                compile_backend="eager", compile_dtypes=("fp32",),
                model_overrides={"encoder_channels": [8, 16, 24, 32, 48], "trunk_channels": [32, 32, 24],
                                 "head_channels": [16, 8]})


# ----------------------------------------------------------------------------- helpers


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device: torch.device) -> float:
    sync(device)
    start = time.perf_counter()
    fn()
    sync(device)
    return time.perf_counter() - start


def median(values) -> float:
    return float(statistics.median(values))


def load_recipe(mode: Mode):
    from mmsf.config import load_config
    from mmsf.training.config import ExperimentConfig

    cfg = load_config(RECIPE, ExperimentConfig)
    if (mode.height, mode.width) != (cfg.train_data.height, cfg.train_data.width):
        data = dataclasses.replace(cfg.train_data, height=mode.height, width=mode.width)
        cfg = dataclasses.replace(cfg, train_data=data)
    if mode.model_overrides is not None:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, overrides=mode.model_overrides))
    return cfg


def random_clip(mode: Mode, *, seed: int = 0):
    from mmsf.data.loading.batch import ClipBatch

    gen = torch.Generator().manual_seed(seed)
    h, w = mode.height, mode.width
    k = torch.tensor([[[0.87 * w, 0.0, (w - 1) / 2], [0.0, 2.8 * h, (h - 1) / 2], [0.0, 0.0, 1.0]]])
    return ClipBatch(left=torch.rand((1, 5, 3, h, w), generator=gen),
                     right=torch.rand((1, 5, 3, h, w), generator=gen),
                     k_left=k, k_right=k.clone(), baseline=torch.tensor([0.54]), keys=["gpu-check"]
                     ).to(mode.device)


def eval_model(mode: Mode, dtype: str):
    """(model, forward()) for ``dtype`` fp32 (contiguous) or bf16 (autocast + channels_last)."""
    import contextlib

    from mmsf.models import build_model

    cfg = load_recipe(mode)
    torch.manual_seed(0)
    model = build_model(cfg.model.preset, **cfg.model.overrides).eval().to(mode.device)
    if dtype == "bf16":
        model = model.to(memory_format=torch.channels_last)
    batch = random_clip(mode)

    def forward(net=model):
        cast = (torch.autocast(mode.device.type, dtype=torch.bfloat16) if dtype == "bf16"
                else contextlib.nullcontext())
        with torch.no_grad(), cast:
            net(batch.left, batch.k_left)

    return model, forward


def peak_memory(mode: Mode) -> dict:
    if mode.device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(mode.device)
        return {"peak_bytes": peak, "peak_gb": peak / GB, "peak_kind": "torch.cuda.max_memory_allocated"}
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"peak_bytes": rss, "peak_gb": rss / GB, "peak_kind": "process max RSS (CPU run)"}


def reset_peak(mode: Mode) -> None:
    if mode.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(mode.device)


def tf32_flags() -> dict:
    return {"matmul_allow_tf32": torch.backends.cuda.matmul.allow_tf32,
            "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32}


# ----------------------------------------------------------------------------- sections (children)


def section_forward(mode: Mode, emit) -> dict:
    steps = 3  # a 5-frame clip = 3 triplets
    result = {"height": mode.height, "width": mode.width, "time_steps": steps, "repeats": mode.repeats,
              "warmup": mode.warmup, **tf32_flags()}
    for dtype in ("fp32", "bf16"):
        _, forward = eval_model(mode, dtype)
        for _ in range(mode.warmup):
            forward()
        reset_peak(mode)
        times = [timed(forward, mode.device) for _ in range(mode.repeats)]
        result[dtype] = {"ms_per_clip": median(times) * 1e3, "ms_per_step": median(times) / steps * 1e3,
                         "ms_per_step_min": min(times) / steps * 1e3, **peak_memory(mode)}
        print(f"  forward {dtype}: {result[dtype]['ms_per_step']:.2f} ms per time step", flush=True)
        emit(result)
    return result


def _trainer(mode: Mode, out_dir: Path):
    """The trainer's own Run (model, step module, Adam, schedule) for the KITTI recipe on ``mode``."""
    from mmsf.models import build_model
    from mmsf.training.distributed import DistInfo
    from mmsf.training.fit import place_model, resolve_flags, start
    from mmsf.training.self_supervised import SelfSupStep

    cfg = load_recipe(mode)
    info = DistInfo(rank=0, local_rank=0, world_size=1, device=mode.device)
    amp, channels_last = resolve_flags(cfg.run, mode.device)
    torch.manual_seed(cfg.run.seed)
    model = place_model(build_model(cfg.model.preset, **cfg.model.overrides), mode.device,
                        channels_last=channels_last)
    step_module = SelfSupStep(model, loss_config=cfg.loss, amp=amp)
    run = start(out_dir=out_dir, info=info, model=model, step_module=step_module, streams=[], validate=None,
                val_key="total", config=cfg, resume=False, max_steps=None)
    return cfg, run, {"amp_bf16": amp, "channels_last": channels_last, "preset": cfg.model.preset}


def _train_steps(run, batch, mode: Mode, count: int) -> list[float]:
    from mmsf.training.fit import train_step

    times = []
    for _ in range(count):
        start = time.perf_counter()
        values, _, applied = train_step(run, batch)
        sync(mode.device)
        times.append(time.perf_counter() - start)
        if not applied or not all(map(lambda v: v == v, values.values())):
            raise RuntimeError(f"non-finite loss or gradients at step {run.state.step}: {values}")
    return times


def section_train(mode: Mode, emit) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cfg, run, flags = _trainer(mode, Path(tmp))
        batch = random_clip(mode)
        result = {"height": mode.height, "width": mode.width, "recipe": str(RECIPE.relative_to(ROOT)),
                  "timed_steps": mode.repeats, "warmup": mode.warmup, **flags, **tf32_flags()}
        peak = 0
        for phase, step in (("detach", 0), ("after_detach", cfg.detach_steps)):
            run.state.step = step  # train_step detaches the disparity for steps < detach_steps
            _train_steps(run, batch, mode, mode.warmup)
            reset_peak(mode)
            times = _train_steps(run, batch, mode, mode.repeats)
            memory = peak_memory(mode)
            peak = max(peak, memory["peak_bytes"])
            result[phase] = {"s_per_step": median(times), "steps_per_s": 1.0 / median(times), **memory}
            print(f"  train ({phase}): {1 / median(times):.2f} steps/s, peak {memory['peak_gb']:.2f} GB",
                  flush=True)
            emit(result)
        result["peak_bytes"], result["peak_gb"] = peak, peak / GB
    return result


def _loader_shards(tmp: Path, workers: int) -> list[str]:
    """Shards of one KITTI-sized drive (375x1242 PNGs of smooth noise, see mmsf.synth.kitti_like)."""
    from mmsf.data.formats.splits import Split, write_split
    from mmsf.data.shards.index import shard_urls
    from mmsf.data.shards.raw_clips import write_raw_shards
    from mmsf.synth.kitti_like import make_tree

    frames = 24
    names = make_tree(tmp / "raw", 1, frames)
    write_split(Split(tuple(names), (), (), {names[0]: frames}, str(tmp / "raw")), tmp / "split.json")
    write_raw_shards(split_path=tmp / "split.json", subset="train", root=tmp / "raw", out_dir=tmp / "shards",
                     num_shards=max(2, min(workers, 5)), progress=False)
    return shard_urls(tmp / "shards")


def _fed(run, urls: list[str], data, mode: Mode) -> dict:
    """The trainer's step fed by the loader; the first ``warmup`` steps (worker start-up) are not timed.
    Busy = time from a batch's arrival to the end of its step (copy to the device included) / wall."""
    from mmsf.data.loading.loader import make_loader

    data = dataclasses.replace(data, epoch_samples=mode.loader_samples + mode.warmup)
    busy, wall_start, steps = 0.0, None, 0
    for i, batch in enumerate(make_loader(urls, data)):
        if i == mode.warmup:
            wall_start = time.perf_counter()
        t0 = time.perf_counter()
        _train_steps(run, batch.to(mode.device).normalised(), mode, 1)
        if wall_start is not None:
            busy += time.perf_counter() - t0
            steps += 1
    wall = time.perf_counter() - wall_start
    print(f"  loader ({data.num_workers} workers) feeding the step: {steps / wall:.2f} steps/s, "
          f"GPU busy {busy / wall:.2f}", flush=True)
    return {"workers": data.num_workers, "fed_steps": steps, "fed_steps_per_s": steps / wall,
            "gpu_busy": busy / wall, "seconds": wall}


def section_loader(mode: Mode, emit) -> dict:
    from mmsf.data.loading.loader import make_loader

    cfg = load_recipe(mode)
    workers = cfg.train_data.num_workers if mode.loader_workers is None else mode.loader_workers
    n = mode.loader_samples
    with tempfile.TemporaryDirectory() as tmp:
        urls = _loader_shards(Path(tmp), workers)
        data = dataclasses.replace(cfg.train_data, num_workers=workers, epoch_samples=n + 1)
        # (a) the loader alone; timing starts at the first batch (worker start-up excluded)
        start, count = None, 0
        for batch in make_loader(urls, data):
            if start is None:
                start = time.perf_counter()
                continue
            count += len(batch.keys)
        alone = count / (time.perf_counter() - start)
        print(f"  loader alone: {alone:.1f} samples/s ({workers} workers)", flush=True)
        result = {"workers": workers, "cpu_count": os.cpu_count(), "samples_alone_per_s": alone,
                  "source_frames": "375x1242 PNG", "height": mode.height, "width": mode.width,
                  "output": data.output}
        emit(result)
        # (b) feeding the trainer's step with the recipe's workers; (c) the step on a resident clip
        (Path(tmp) / "run").mkdir()
        _, run, flags = _trainer(mode, Path(tmp) / "run")
        result.update(flags)
        fed = _fed(run, urls, data, mode)
        resident = _train_steps(run, random_clip(mode), mode, max(2, min(n, 10)))
        result.update({k: v for k, v in fed.items() if k not in ("workers", "seconds")})
        result["resident_steps_per_s"] = 1.0 / median(resident)
        result["fed_over_resident"] = result["fed_steps_per_s"] / result["resident_steps_per_s"]
        emit(result)
        # (d) starved with the recipe's workers: would the cores this machine has keep the GPU busy?
        more = min(32, (os.cpu_count() or 1) - 2)
        if mode.name == "cuda" and result["gpu_busy"] < 0.9 and more > workers and fed["seconds"] < 30:
            result["more_workers"] = _fed(run, urls, dataclasses.replace(data, num_workers=more), mode)
    return result


def section_compiled(mode: Mode, emit) -> dict:
    steps = 3
    result = {"backend": mode.compile_backend, "height": mode.height, "width": mode.width,
              "repeats": mode.repeats}
    for dtype in mode.compile_dtypes:
        import torch._dynamo

        torch._dynamo.reset()
        model, forward = eval_model(mode, dtype)
        compiled = torch.compile(model, backend=mode.compile_backend)
        def run_compiled(forward=forward, compiled=compiled):
            forward(compiled)

        compile_s = timed(run_compiled, mode.device)
        for _ in range(mode.warmup):
            forward()
            run_compiled()
        rounds = [(timed(forward, mode.device), timed(run_compiled, mode.device))
                  for _ in range(mode.repeats)]
        eager, comp = zip(*rounds)
        result[dtype] = {"compile_s": compile_s, "eager_ms_per_step": median(eager) / steps * 1e3,
                         "compiled_ms_per_step": median(comp) / steps * 1e3,
                         "eager_over_compiled": median(e / c for e, c in rounds)}
        print(f"  compiled {dtype}: {result[dtype]['compiled_ms_per_step']:.2f} ms per time step "
              f"(eager/compiled {result[dtype]['eager_over_compiled']:.2f}, compile {compile_s:.0f} s)",
              flush=True)
        emit(result)
    return result


SECTION_FUNCTIONS = {"forward": section_forward, "train": section_train, "loader": section_loader,
                     "compiled": section_compiled}


def run_child(section: str, mode_name: str, part: Path) -> int:
    mode = CUDA_MODE if mode_name == "cuda" else CPU_MODE
    if mode.device.type == "cpu":
        torch.set_num_threads(1)  # a shared CI machine: one thread is the least disturbed
    def emit(partial: dict) -> None:  # what is measured so far survives a timeout of the section
        atomic_write_json(part, {**partial, "partial": True})

    atomic_write_json(part, SECTION_FUNCTIONS[section](mode, emit))
    return 0


