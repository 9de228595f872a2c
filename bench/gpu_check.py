"""The GPU check: the ``cuda`` tests, then the GPU measurements next to their targets, as JSON.

    bash bench/gpu_check.sh [--out DIR]                # picks a Python with CUDA torch (see there)
    python bench/gpu_check.py [--out results/gpu_check] [--budget-s 480] [--sections a,b,...]

Sections, in this order, each in a child process with its own time limit (a crash or a hang of one
costs only that section, and the run ends inside ``--budget-s``):

- ``tests``: ``pytest -m cuda tests/test_cuda.py`` (CPU vs CUDA fp32, bf16 autocast, channels_last, the
  device normalisation, a 20-step CUDA run, a CUDA checkpoint on the CPU, evaluate, torchrun, nccl);
- ``forward``: the KITTI recipe's network, forward per time step of a 5-frame clip (3 time steps) at
  256x832, fp32 and bf16 (autocast + channels_last, the trainer's CUDA setting), warm-up excluded,
  synchronised, median of the repeats;
- ``train``: optimizer steps/s and peak ``torch.cuda.max_memory_allocated`` of the KITTI recipe
  (``configs/experiments/kitti_selfsup.yaml``) at 256x832 on a clip resident on the GPU, through the
  trainer's own ``start``/``train_step``: once in the detached-disparity phase (the first 12,660 steps)
  and once after it;
- ``loader``: the recipe's loader (its workers, augmentation, uint8 output) on shards of KITTI-sized
  375x1242 PNGs: samples/s alone, then feeding the training step; GPU-busy fraction = time in the step /
  wall time (1.0 = the GPU never waits for data); below 0.9 it is measured again with all but two of
  the machine's cores as workers;
- ``compiled``: ``torch.compile`` of the same network, bf16 then fp32, timed alternately with the eager
  model (eager/compiled ratio per round, median); the compile time is reported apart.

Without CUDA it says so, runs the tests (all skip) and the same sections on the CPU at 32x96 with 2
timed steps (``torch.compile`` with the ``eager`` backend: dynamo only, no code generation), so CI can
check that the script works; the CPU numbers are not the targets' numbers. Exit status: 0 when every
section ran (on a GPU also: no test failed); missed targets are reported, not failed.
Output: ``OUT/gpu_check.json`` (rewritten atomically after every section; ``complete`` is true at the end).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import torch  # noqa: E402

from mmsf.utils.io import atomic_write_json  # noqa: E402

RECIPE = ROOT / "configs" / "experiments" / "kitti_selfsup.yaml"
SECTIONS = ("tests", "forward", "train", "loader", "compiled")
# Seconds each section may take at most on a GPU (the budget left caps them further).
SECTION_LIMIT_S = {"tests": 200, "forward": 60, "train": 90, "loader": 100, "compiled": 240}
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

# (key in the JSON, label, unit, target, comparison): checked on a GPU only.
TARGETS = (
    ("forward.bf16.ms_per_step", "forward per time step, bf16, eager", "ms", 15.0, "<="),
    ("compiled.bf16.compiled_ms_per_step", "forward per time step, bf16, compiled", "ms", 15.0, "<="),
    ("train.after_detach.steps_per_s", "training steps/s (after the detach phase)", "1/s", 8.0, ">="),
    ("train.detach.steps_per_s", "training steps/s (detach phase)", "1/s", 8.0, ">="),
    ("train.peak_gb", "training peak memory (max_memory_allocated)", "GB", 4.9, "<="),
    ("loader.gpu_busy", "GPU busy while the loader feeds it", "fraction", 0.90, ">="),
)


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
    """Shards of one KITTI-sized drive (375x1242 PNGs of smooth noise, see bench/shard.py)."""
    from shard import make_tree

    from mmsf.data.formats.splits import Split, write_split
    from mmsf.data.shards.index import shard_urls
    from mmsf.data.shards.raw_clips import write_raw_shards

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


# ----------------------------------------------------------------------------- the parent


def run_limited(cmd: list[str], timeout: float, **kwargs) -> tuple[int, str]:
    """Run ``cmd`` in a process group of its own; -> (exit code, stderr). On timeout the whole group
    (the child's own children too: torchrun, loader workers) is killed and TimeoutExpired raised."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, **kwargs)
    try:
        _, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    return proc.returncode, stderr


def run_tests(timeout: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        junit = Path(tmp) / "junit.xml"
        cmd = [sys.executable, "-m", "pytest", "-m", "cuda", "-q", "-p", "no:cacheprovider",
               f"--junitxml={junit}", "tests/test_cuda.py"]
        code, stderr = run_limited(cmd, timeout)  # pytest's report goes to stdout, live
        if not junit.exists():
            raise RuntimeError(f"pytest wrote no report (exit {code}): {stderr[-500:]}")
        cases = ET.parse(junit).getroot().iter("testcase")
        outcome: dict[str, str] = {}
        failures: dict[str, str] = {}
        for case in cases:
            kinds = {child.tag for child in case}
            name = case.get("name")
            outcome[name] = ("failed" if kinds & {"failure", "error"} else
                             "skipped" if "skipped" in kinds else "passed")
            for child in case:
                if child.tag in ("failure", "error"):
                    failures[name] = f"{child.get('message', '')}\n{(child.text or '')[-3000:]}"
    counts = {k: sum(v == k for v in outcome.values()) for k in ("passed", "failed", "skipped")}
    return {"exit_code": code, **counts, "tests": outcome, "failures": failures}


def lookup(results: dict, key: str):
    value = results
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def target_rows(results: dict, mode: Mode) -> list[dict]:
    rows = []
    for key, label, unit, target, op in TARGETS:
        value = lookup(results, key)
        met = None
        if value is not None and mode.name == "cuda":
            met = value <= target if op == "<=" else value >= target
        rows.append({"key": key, "label": label, "unit": unit, "target": f"{op} {target:g}",
                     "measured": value, "met": met})
    return rows


def device_info(mode: Mode) -> dict:
    info = {"mode": mode.name, "torch": torch.__version__, "python": platform.python_version(),
            "cpu_count": os.cpu_count(), "host": platform.node()}
    if mode.name == "cuda":
        props = torch.cuda.get_device_properties(0)
        info.update({"name": torch.cuda.get_device_name(0), "cuda": torch.version.cuda,
                     "capability": f"{props.major}.{props.minor}", "memory_gb": props.total_memory / GB,
                     "multiprocessors": props.multi_processor_count})
    else:
        info["name"] = f"CPU ({platform.processor() or platform.machine()})"
    return info


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "gpu_check")
    parser.add_argument("--budget-s", type=float, default=480.0, help="the whole run's wall-clock limit")
    parser.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated of {SECTIONS}")
    parser.add_argument("--cpu", action="store_true", help="the CPU smoke run even where CUDA is available")
    parser.add_argument("--section", choices=sorted(SECTION_FUNCTIONS), help=argparse.SUPPRESS)
    parser.add_argument("--mode", choices=("cuda", "cpu"), help=argparse.SUPPRESS)
    parser.add_argument("--part", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.section:
        return run_child(args.section, args.mode, args.part)

    t_start = time.perf_counter()
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        parser.error(f"unknown sections {unknown}; choose from {SECTIONS}")
    mode = CUDA_MODE if torch.cuda.is_available() and not args.cpu else CPU_MODE
    if mode.name == "cpu":
        why = "--cpu given" if args.cpu else "no CUDA device (torch.cuda.is_available() is False)"
        print(f"gpu_check: {why}: the cuda tests skip and every section runs on the CPU at "
              f"{mode.height}x{mode.width}, tiny network, {mode.repeats} timed steps (a smoke run; "
              "targets not checked)")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"schema": 1, "complete": False, "mode": mode.name, "device": device_info(mode),
                     "started_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                     "budget_s": args.budget_s, "size": [mode.height, mode.width], "sections": {}}
    print(f"gpu_check on {results['device']['name']} (torch {torch.__version__}), "
          f"budget {args.budget_s:.0f} s", flush=True)
    path = out / "gpu_check.json"
    failed = False
    for section in SECTIONS:
        if section not in sections:
            continue
        left = args.budget_s - (time.perf_counter() - t_start)
        limit = min(SECTION_LIMIT_S[section], left) if mode.name == "cuda" else left
        entry: dict = {"status": "ok"}
        t0 = time.perf_counter()
        print(f"[{section}] (limit {limit:.0f} s)", flush=True)
        part = out / f".{section}.part.json"
        try:
            if limit < 5:
                raise TimeoutError(f"skipped: {left:.0f} s of the budget left")
            if section == "tests":
                entry.update(run_tests(limit))
                if entry["failed"] or entry["exit_code"] not in (0, 5):
                    entry["status"] = "failed"
            else:
                cmd = [sys.executable, str(Path(__file__).resolve()), "--section", section,
                       "--mode", mode.name, "--part", str(part)]
                code, stderr = run_limited(cmd, limit)
                if code != 0:
                    raise RuntimeError(f"exit {code}: {stderr[-1500:]}")
        except subprocess.TimeoutExpired:
            entry = {"status": "timeout", "error": f"ran past its {limit:.0f} s limit"}
        except (TimeoutError, RuntimeError, OSError, ValueError) as exc:
            entry = {"status": "timeout" if isinstance(exc, TimeoutError) else "failed", "error": str(exc)}
        if part.exists():  # a section that failed or timed out keeps what it measured before
            entry = {**json.loads(part.read_text()), **entry}
            part.unlink()
        entry["seconds"] = time.perf_counter() - t0
        if entry["status"] != "ok":
            failed = True
            print(f"[{section}] {entry['status']}: {entry.get('error', '')}", flush=True)
        results["sections"][section] = entry
        results["elapsed_s"] = time.perf_counter() - t_start
        atomic_write_json(path, results)

    results["targets"] = target_rows(results["sections"], mode)
    results["complete"] = True
    results["elapsed_s"] = time.perf_counter() - t_start
    atomic_write_json(path, results)
    print(f"\n{results['device']['name']}, {mode.height}x{mode.width}, {results['elapsed_s']:.0f} s:")
    for row in results["targets"]:
        value = "not measured" if row["measured"] is None else f"{row['measured']:.3g} {row['unit']}"
        verdict = {True: "met", False: "MISSED", None: "n/a"}[row["met"]]
        print(f"  {row['label']:48s} {value:>16s}   target {row['target']:>8s}   {verdict}")
    compiled = results["sections"].get("compiled", {})
    for dtype in mode.compile_dtypes:
        if dtype in compiled:
            print(f"  {'eager / compiled, ' + dtype:48s} {compiled[dtype]['eager_over_compiled']:>16.2f}")
    more = results["sections"].get("loader", {}).get("more_workers")
    if more:
        label = f"GPU busy with {more['workers']} loader workers"
        print(f"  {label:48s} {more['gpu_busy']:>16.3f}")
    print(f"wrote {path}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
