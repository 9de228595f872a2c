"""Self-supervised training study: settings x seeds, learning curves, one table and one picture.

Each setting is a set of changes of a base experiment YAML (``configs/experiments/``); every
setting runs once per seed pair (run.seed, train_data.seed) through ``python -m mmsf train`` with the
learning curve on (``--eval-shards``), then ``python -m mmsf evaluate`` scores the final checkpoint on
a larger KITTI 2015-style set. Runs are resumable (a finished run is kept; a killed one resumes), and
``--parallel`` runs that many trainings at once (``--threads`` each).

    python studies/selfsup_study.py --study studies/configs/synthetic_selfsup.yaml \\
        --shards results/synthetic/shards --out results/study/synthetic

writes OUT/<setting>/seed<k>/ (config.yaml, the run folder, metrics.json), OUT/study.json (every
learning-curve point and final metric), OUT/study.md (the table: mean and spread over seeds) and
OUT/study.png (Fl-all, D1-all and the flow-length ratio against steps, one colour per setting).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

from mmsf.config import ConfigError, from_dict, merge_config, read_config, read_yaml
from mmsf.training.config import ExperimentConfig
from mmsf.training.learning_curve import chart, read_log
from mmsf.viz.figures import write_png

COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34)]
CURVE_KEYS = ("D1", "Fl", "Fl_middle", "SF", "flow_len_ratio", "flow_cosine", "Fl_zero_motion")
FINAL_KEYS = ("D1", "D2", "Fl", "SF", "Fl_middle", "Fl_zero_motion")


def load_study(path: Path) -> dict:
    """The study YAML: ``base`` (an experiment YAML, relative to the study's folder, resolved as
    ``mmsf train`` resolves its own ``base:``), ``seeds``, optional ``max_steps`` and ``common``, and
    ``settings`` (name -> changes of the base)."""
    study = read_yaml(path)
    if not isinstance(study, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    unknown = set(study) - {"base", "seeds", "max_steps", "common", "settings"}
    if unknown:
        raise ConfigError(f"{path}: unknown keys {sorted(unknown)}")
    for key in ("base", "seeds", "settings"):
        if key not in study:
            raise ConfigError(f"{path}: missing key {key!r}")
    return study


def setting_config(base: dict, changes: list[dict], where: str) -> dict:
    """``base`` with each of ``changes`` on top (the ``base:`` merge), checked as ``mmsf train`` will
    check it, so that a mistyped key fails here, naming the study file and the setting."""
    config = base
    for change in changes:
        config = merge_config(config, change)
    from_dict(ExperimentConfig, config, where)
    return config


def run_one(*, setting: str, seed: list[int], config: dict, args, max_steps: int | None) -> Path:
    run_dir = args.out / setting / f"seed{seed[0]}"
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = run_dir / "config.yaml"
    cfg_path.write_text(yaml.safe_dump(config, sort_keys=False), encoding="utf-8")
    model_dir = run_dir / "run"
    env = dict(os.environ)
    shards = args.shards
    if not (model_dir / "final.ckpt").is_file():
        cmd = [sys.executable, "-m", "mmsf", "train", "--config", str(cfg_path), "--out", str(model_dir),
               "--train-shards", str(shards / "train"), "--val-shards", str(shards / "val"),
               "--eval-shards", str(shards / args.eval_set), "--resume", "--on-config-change", "restart",
               "--threads", str(args.threads)]
        if max_steps:
            cmd += ["--max-steps", str(max_steps)]
        with open(run_dir / "train.log", "w", encoding="utf-8") as log:
            subprocess.run(cmd, check=True, stdout=log, stderr=subprocess.STDOUT, env=env)
    metrics = run_dir / "metrics.json"
    if args.final_set and not metrics.is_file():
        cmd = [sys.executable, "-m", "mmsf", "evaluate", "--checkpoint", str(model_dir / "final.ckpt"),
               "--data", str(shards / args.final_set), "--out", str(metrics), "--quiet", "--workers", "0",
               "--precision", args.eval_precision]
        with open(run_dir / "evaluate.log", "w", encoding="utf-8") as log:
            threads = {"OMP_NUM_THREADS": str(args.threads)}
            subprocess.run(cmd, check=True, stdout=log, stderr=subprocess.STDOUT, env={**env, **threads})
    return run_dir


def final_metrics(path: Path, zero_motion_fl: float | None) -> dict[str, float]:
    """D1/D2/Fl/SF-all (occ GT) of an evaluate metrics file, the middle step's Fl-all (clip 08..12) and
    the zero-motion Fl-all of the same images when known."""
    if not path.is_file():
        return {}
    m = json.loads(path.read_text(encoding="utf-8"))
    out = {k: float(m["occ"][k]["all"]) for k in ("D1", "D2", "Fl", "SF")}
    middle = m.get("diagnostics", {}).get("window_08_12", {}).get("occ", {}).get("Fl")
    if middle is not None:
        out["Fl_middle"] = float(middle["all"])
    if zero_motion_fl is not None:
        out["Fl_zero_motion"] = zero_motion_fl
    return out


def collect(study: dict, args) -> dict:
    result: dict = {"settings": {}}
    zero_motion_fl = None
    if args.zero_motion:
        zero = json.loads(args.zero_motion.read_text(encoding="utf-8"))
        zero_motion_fl = float(zero["occ"]["Fl"]["all"])
    for setting in study["settings"]:
        runs = []
        for seed in study["seeds"]:
            run_dir = args.out / setting / f"seed{seed[0]}"
            log = run_dir / "run" / "train_log.jsonl"
            if not log.is_file():
                continue
            evals = read_log(log).get("eval", [])
            curve = [{k: r[k] for k in ("step", *CURVE_KEYS) if k in r} for r in evals]
            final = final_metrics(run_dir / "metrics.json", zero_motion_fl)
            runs.append({"seed": seed, "curve": curve, "final": final})
        result["settings"][setting] = {"overrides": study["settings"][setting] or {}, "runs": runs}
    return result


def _mean_spread(values: list[float]) -> str:
    if not values:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{np.mean(values):.2f} ±{(max(values) - min(values)) / 2:.2f}"


def table(result: dict) -> str:
    """Markdown: per setting the mean over seeds (± half their range) of the final metrics (or, for runs
    without a final evaluation, of the learning curve's last point on the held-out images)."""
    lines = ["| setting | overrides | seeds | D1-all | Fl-all | Fl-all middle step | SF-all | Fl margin over "
             "zero motion | flow length / GT (held-out, last point) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, entry in result["settings"].items():
        runs = entry["runs"]
        if not runs:
            continue

        def scores(run):  # the final evaluation, else the learning curve's last point
            return run["final"] or (run["curve"][-1] if run["curve"] else {})

        def col(key, runs=runs):
            return [scores(r)[key] for r in runs if key in scores(r)]

        margins = [scores(r)["Fl_zero_motion"] - scores(r)["Fl"] for r in runs
                   if "Fl" in scores(r) and "Fl_zero_motion" in scores(r)]
        steps = sorted({str(r["curve"][-1]["step"]) for r in runs if r["curve"]})
        ratio = [r["curve"][-1]["flow_len_ratio"] for r in runs
                 if r["curve"] and "flow_len_ratio" in r["curve"][-1]]
        overrides = json.dumps(entry["overrides"], separators=(",", ":")) if entry["overrides"] else "–"
        where = "final" if all(r["final"] for r in runs) else f"step {'/'.join(steps)}, held-out"
        lines.append(f"| {name} | `{overrides}` | {len(runs)} ({where}) | {_mean_spread(col('D1'))} | "
                     f"{_mean_spread(col('Fl'))} | {_mean_spread(col('Fl_middle'))} | "
                     f"{_mean_spread(col('SF'))} | "
                     f"{_mean_spread(margins)} | {_mean_spread(ratio)} |")
    return "\n".join(lines) + "\n"


def picture(result: dict, out: Path) -> None:
    series = {"Fl": [], "D1": [], "flow_len_ratio": []}
    steps = [1.0]
    for i, (name, entry) in enumerate(result["settings"].items()):
        colour = COLOURS[i % len(COLOURS)]
        for j, run in enumerate(entry["runs"]):
            for key in series:
                pts = [(p["step"], p[key]) for p in run["curve"] if key in p]
                if not pts:
                    continue
                x, y = np.array([p[0] for p in pts], float), np.array([p[1] for p in pts], float)
                steps.append(float(x.max()))
                label = f"{name} s{run['seed'][0]}"
                series[key].append((x, y, label, colour, j > 0))
    x_range = (0.0, max(steps))
    panels = [
        chart(series["Fl"], title="Fl-all (%), 7 held-out images, 10->11 (lower is better)", x_range=x_range,
               y_range=(50.0, 100.0), size=(360, 980)),
        chart(series["D1"], title="D1-all (%)", x_range=x_range, y_range=(0.0, 100.0), size=(360, 980)),
        chart(series["flow_len_ratio"], title="mean |predicted flow| / |GT flow|", x_range=x_range,
               log_y=True, size=(360, 980)),
    ]
    write_png(out, np.concatenate(panels, axis=0))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--study", type=Path, required=True, help="study YAML: base, seeds, max_steps, settings")
    p.add_argument("--shards", type=Path, required=True,
                   help="the pipeline's shard folder (train/, val/, ...)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--eval-set", default="kitti2015_val", help="learning-curve shard set under --shards")
    p.add_argument("--final-set", default="kitti2015_all", help="final evaluation shard set ('' = none)")
    p.add_argument("--zero-motion", type=Path, default=None,
                   help="metrics JSON of the zero-motion baseline on the final set (for the Fl margin)")
    p.add_argument("--parallel", type=int, default=1, help="trainings at once")
    p.add_argument("--threads", type=int, default=1, help="torch threads per training")
    p.add_argument("--eval-precision", default="fp32", choices=("auto", "fp32", "bf16"),
                   help="arithmetic of the final evaluation (fp32: only the training differs)")
    p.add_argument("--only", nargs="*", default=None, help="run only these settings")
    p.add_argument("--collect-only", action="store_true", help="only (re)write study.json/.md/.png")
    args = p.parse_args(argv)
    study = load_study(args.study)
    base = read_config(args.study.parent / study["base"])
    jobs = []  # seed-major, so that runs side by side (--parallel) are of different settings
    for seed in study["seeds"]:
        for setting, overrides in study["settings"].items():
            if args.only is not None and setting not in args.only:
                continue
            config = setting_config(base, [study.get("common") or {}, overrides or {},
                                           {"run": {"seed": seed[0]}, "train_data": {"seed": seed[1]}}],
                                    f"{args.study}: settings.{setting}")
            jobs.append((setting, seed, config))
    if not args.collect_only:
        with cf.ThreadPoolExecutor(max_workers=args.parallel) as pool:
            futures = {pool.submit(run_one, setting=s, seed=seed, config=c, args=args,
                                   max_steps=study.get("max_steps")): (s, seed) for s, seed, c in jobs}
            for fut in cf.as_completed(futures):
                s, seed = futures[fut]
                try:
                    print(f"done {s} seed {seed}: {fut.result()}", flush=True)
                except subprocess.CalledProcessError as exc:
                    print(f"FAILED {s} seed {seed}: {exc}", flush=True)
    result = collect(study, args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "study.json").write_text(json.dumps(result, indent=1), encoding="utf-8")
    (args.out / "study.md").write_text(table(result), encoding="utf-8")
    picture(result, args.out / "study.png")
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
