"""The GPU check: the ``cuda`` tests, then the GPU measurements next to their targets, as JSON.

    bash bench/gpu_check.sh [--out DIR]                # picks a Python with CUDA torch (see there)
    python gpu_check/gpu_check.py [--out results/gpu_check] [--budget-s 480] [--sections a,b,...]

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
import datetime
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import torch

# gpu_check.py runs as a script: its folder is on sys.path.
from sections import CPU_MODE, CUDA_MODE, GB, ROOT, SECTION_FUNCTIONS, SECTIONS, Mode, run_child

from mmsf.utils.io import atomic_write_json

# Seconds each section may take at most on a GPU (the budget left caps them further).
SECTION_LIMIT_S = {"tests": 200, "forward": 60, "train": 90, "loader": 100, "compiled": 240}

# (key in the JSON, label, unit, target, comparison): checked on a GPU only.
TARGETS = (
    ("forward.bf16.ms_per_step", "forward per time step, bf16, eager", "ms", 15.0, "<="),
    ("compiled.bf16.compiled_ms_per_step", "forward per time step, bf16, compiled", "ms", 15.0, "<="),
    ("train.after_detach.steps_per_s", "training steps/s (after the detach phase)", "1/s", 8.0, ">="),
    ("train.detach.steps_per_s", "training steps/s (detach phase)", "1/s", 8.0, ">="),
    ("train.peak_gb", "training peak memory (max_memory_allocated)", "GB", 4.9, "<="),
    ("loader.gpu_busy", "GPU busy while the loader feeds it", "fraction", 0.90, ">="),
)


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
