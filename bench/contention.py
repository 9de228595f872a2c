"""How much a second CPU process slows mmsf down, with and without mmsf's thread settings.

Each measurement runs the network's forward pass (5-frame clip, 64x208, the synthetic recipe's input)
in worker processes and reports the median time per forward. Side by side in one run:

* ``torch default``: OMP_WAIT_POLICY unset, 2 threads per process (torch's choice on 2 cores);
* ``mmsf``: OMP_WAIT_POLICY=PASSIVE (set by the ``mmsf`` command line) and 2 threads per process;
* ``mmsf auto``: PASSIVE and the thread count ``mmsf train --threads auto`` picks (the cores not busy
  at start), the second process starting while the first runs.

For each, one process alone and then two at once; the printed slowdown is (time with two at once) /
(time alone). Two processes on 2 cores should at best halve throughput (slowdown 2.0).

    .venv/bin/python bench/contention.py [--seconds 12] [--size 64x208]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time


def worker(args: argparse.Namespace) -> None:
    import torch

    from mmsf.models import build_model
    from mmsf.utils.threads import configure_cpu_threads

    configure_cpu_threads(args.threads)
    h, w = (int(x) for x in args.size.lower().split("x"))
    torch.manual_seed(0)
    model = build_model("mmsf").eval()
    frames = torch.rand(1, 5, 3, h, w)
    k = torch.tensor([[[0.6 * w, 0.0, w / 2], [0.0, 1.9 * h, h / 2], [0.0, 0.0, 1.0]]])
    times = []
    with torch.no_grad():
        model(frames, k)  # warm-up
        deadline = time.perf_counter() + args.seconds
        while time.perf_counter() < deadline or len(times) < 3:
            start = time.perf_counter()
            model(frames, k)
            times.append(time.perf_counter() - start)
    print(json.dumps({"median_s": statistics.median(times), "threads": torch.get_num_threads(),
                      "policy": os.environ.get("OMP_WAIT_POLICY", "unset")}))


def launch(policy: str | None, threads: int | None, args: argparse.Namespace) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if policy:
        env["OMP_WAIT_POLICY"] = policy
    cmd = [sys.executable, __file__, "--worker", "--seconds", str(args.seconds), "--size", args.size]
    if threads is not None:
        cmd += ["--threads", str(threads)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True)


def result(proc: subprocess.Popen) -> dict:
    out, _ = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"worker failed with exit code {proc.returncode}")
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=12.0, help="timed seconds per worker")
    parser.add_argument("--size", default="64x208")
    parser.add_argument("--threads", default=None, help=argparse.SUPPRESS)  # a number or "auto"
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    settings = [("torch default", None, 2), ("mmsf (PASSIVE, 2 threads)", "PASSIVE", 2),
                ("mmsf auto (PASSIVE, free cores)", "PASSIVE", "auto")]
    print(f"forward of a 5-frame clip at {args.size}, {os.cpu_count()} CPUs; median seconds per forward")
    rows = []
    for name, policy, threads in settings:
        alone = result(launch(policy, threads, args))
        first = launch(policy, threads, args)
        time.sleep(min(3.0, args.seconds / 3))  # the second starts while the first is busy
        second = launch(policy, threads, args)
        both = [result(first), result(second)]
        slowdown = statistics.mean(b["median_s"] for b in both) / alone["median_s"]
        rows.append((name, alone, both, slowdown))
        print(f"{name:34s} alone {alone['median_s'] * 1e3:7.1f} ms ({alone['threads']} thr) | two at once "
              f"{both[0]['median_s'] * 1e3:7.1f} / {both[1]['median_s'] * 1e3:7.1f} ms "
              f"({both[0]['threads']}+{both[1]['threads']} thr) | slowdown {slowdown:4.2f}x", flush=True)
    base = rows[0][3]
    for name, _, _, slowdown in rows[1:]:
        print(f"{name}: slowdown {slowdown:.2f}x vs torch default {base:.2f}x "
              f"(ratio {base / slowdown:.2f}; 2.0x slowdown = throughput halved)")


if __name__ == "__main__":
    main()
