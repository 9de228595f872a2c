"""A learning curve: the KITTI devkit metrics of the model being trained, every ``run.eval_every`` steps.

``mmsf train --eval-shards DIR`` (a KITTI 2015-style shard set with GT, e.g. the held-out ids) scores
the current weights in the training process itself, with the evaluation's own code
(``mmsf.evaluation.evaluator``: clip 07..11, last time step, GT resolution; no flip post-processing,
for speed) on the first ``run.eval_images`` images, at step 0 and every ``eval_every`` steps. Logged
as group ``eval`` to TensorBoard and ``train_log.jsonl``: ``D1``, ``D2``, ``Fl``, ``SF`` (occ GT, all
regions, %), ``D1_fg``, ``Fl_fg`` (the moving objects' pixels, KITTI's fg), ``EPE`` (px), ``abs_rel``,
``Fl_zero_motion`` and ``Fl_fg_zero_motion`` (the same images scored with zero flow, the references a
learnt flow must beat) and, when the shards hold frames 07..13 and
``run.eval_diagnostics`` is on, ``Fl_middle``, ``SF_middle``, ``Fl_first`` (the same GT from the
middle step of clip 08..12 and the first step of 09..13), ``flow_len_ratio`` (mean predicted / GT
flow length, benchmark step) and ``flow_cosine``.

``plot_log(train_log.jsonl, out.png)`` draws the training loss and these curves (OpenCV drawing, no
plotting library needed); the hook rewrites ``DIR/learning_curve.png`` after every evaluation.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import cv2
import numpy as np

from mmsf.evaluation import evaluator, loading
from mmsf.viz.figures import write_png

log = logging.getLogger(__name__)

CURVE_PNG = "learning_curve.png"
# (metric key in the "eval" records, label, RGB colour, dashed)
EVAL_CURVES = (
    ("D1", "D1-all", (31, 119, 180), False),
    ("Fl", "Fl-all (last step)", (214, 39, 40), False),
    ("SF", "SF-all", (44, 160, 44), False),
    ("Fl_middle", "Fl-all (middle step)", (255, 127, 14), True),
    ("Fl_zero_motion", "Fl-all, zero motion", (110, 110, 110), True),
)
# the moving objects (KITTI's fg pixels), drawn in a panel of their own
FG_CURVES = (
    ("D1_fg", "D1-fg", (31, 119, 180), False),
    ("Fl_fg", "Fl-fg (last step)", (214, 39, 40), False),
    ("Fl_fg_zero_motion", "Fl-fg, zero motion", (110, 110, 110), True),
)


def zero_motion_counts(gt) -> tuple[int, int, int, int]:
    """(outliers, pixels) of Fl-all, then of Fl-fg (occ GT), for a zero optical flow. The devkit's
    outlier rule (|e| > 3 px and |e| > 5 % of |gt|) with e = gt reduces to |gt| > 3 px."""
    mag = np.linalg.norm(gt.flow_occ.astype(np.float64), axis=-1)
    valid = gt.flow_occ_valid
    fg = valid & (gt.obj_map != 0)
    outlier = mag > 3.0
    return int((outlier & valid).sum()), int(valid.sum()), int((outlier & fg).sum()), int(fg.sum())


class LearningCurve:
    """The evaluation hook of ``fit`` (see the module docstring); call ``run(model, step, logger)``."""

    def __init__(self, *, data_dir: Path, hw: tuple[int, int], every: int, max_images: int,
                 diagnostics: bool, out_dir: Path, device, config: dict | None = None):
        if every <= 0:
            raise ValueError(f"run.eval_every must be positive for a learning curve, got {every}")
        self.data_dir, self.hw, self.every, self.max_images = Path(data_dir), tuple(hw), every, max_images
        self.out_dir, self.device, self.config = Path(out_dir), device, config
        self.frames = len(loading.shard_frames(self.data_dir))
        self.diagnostics = diagnostics and self.frames > 5
        self._zero: tuple[int, int, int, int] | None = None

    def due(self, step: int, *, last: bool) -> bool:
        return step == 0 or last or step % self.every == 0

    def metrics(self, model) -> dict[str, float]:
        """Score ``model`` (eval mode is the caller's business) on the evaluation images."""
        batches, _ = loading.kitti_batches(self.data_dir, hw=self.hw, extra={"config": self.config},
                                           frames=self.frames if self.diagnostics else 5)
        zero = [0, 0, 0, 0]

        def on_prediction(batch, b, gt, pred) -> None:
            if self._zero is None:
                for i, count in enumerate(zero_motion_counts(gt)):
                    zero[i] += count

        acc = evaluator.evaluate_model(model, batches, device=self.device, flip_pp=False,
                                       max_samples=self.max_images, diagnostics=self.diagnostics,
                                       on_prediction=on_prediction)
        if acc.devkit.num_images == 0:
            raise RuntimeError(f"{self.data_dir}: the learning-curve set yielded no image")
        if self._zero is None:
            self._zero = tuple(zero)
        s = acc.summary()
        out = {name: s["occ"][name]["all"] for name in ("D1", "D2", "Fl", "SF")}
        out.update({"EPE": s["EPE"]["occ"], "abs_rel": s["depth"]["abs_rel"],
                    "Fl_zero_motion": 100.0 * self._zero[0] / max(self._zero[1], 1),
                    "images": float(s["num_images"])})
        if self._zero[3] > 0:  # images with moving objects: their own curves
            out.update({"D1_fg": s["occ"]["D1"]["fg"], "Fl_fg": s["occ"]["Fl"]["fg"],
                        "Fl_fg_zero_motion": 100.0 * self._zero[2] / self._zero[3]})
        diag = s["diagnostics"] or {}
        if "window_08_12" in diag:
            out["Fl_middle"] = diag["window_08_12"]["occ"]["Fl"]["all"]
            out["SF_middle"] = diag["window_08_12"]["occ"]["SF"]["all"]
        if "window_09_13" in diag:
            out["Fl_first"] = diag["window_09_13"]["occ"]["Fl"]["all"]
        if "window_07_11" in diag:
            stats = diag["window_07_11"]["flow_stats"]
            out["flow_len_ratio"] = stats["mean_pred_flow_px"] / max(stats["mean_gt_flow_px"], 1e-9)
            if stats["mean_cosine"] is not None:
                out["flow_cosine"] = stats["mean_cosine"]
        return out

    def run(self, model, step: int, logger) -> dict[str, float]:
        """Evaluate, log (group ``eval``) and redraw ``learning_curve.png``."""
        values = self.metrics(model)
        logger.scalars(step, values, group="eval")
        log.info("step %d: eval D1 %.2f Fl %.2f SF %.2f (zero motion Fl %.2f)", step, values["D1"],
                 values["Fl"], values["SF"], values["Fl_zero_motion"])
        if logger.log_path.exists():
            plot_log(logger.log_path, self.out_dir / CURVE_PNG)
        return values


# --------------------------------------------------------------------------------------------------
# plotting (cv2)


def read_log(path: str | Path) -> dict[str, list[dict]]:
    """``train_log.jsonl`` records by event (``train``, ``val``, ``eval``, ...); half lines skipped."""
    out: dict[str, list[dict]] = {}
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: training log not found")
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and "event" in record:
            out.setdefault(record["event"], []).append(record)
    return out


def _series(records: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    pts = [(r["step"], r[key]) for r in records
           if isinstance(r.get(key), (int, float)) and math.isfinite(r[key])]
    pts = sorted(dict(pts).items())  # a resumed run's repeated steps: the last record wins
    return np.array([p[0] for p in pts], float), np.array([p[1] for p in pts], float)


def _nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    span = max(hi - lo, 1e-12)
    raw = span / count
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step) * step
    return [first + i * step for i in range(int((hi - first) / step + 1e-9) + 1)]


def chart(series, *, title: str, x_range, y_range=None, size=(340, 760), log_y=False,
          x_label: str = "step") -> np.ndarray:
    """One chart (RGB uint8): ``series`` = [(x, y, label, rgb, dashed)]."""
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 64, 200, 30, 40
    pw, ph = w - left - right, h - top - bottom
    xs = [s for s in series if len(s[0])]
    x0, x1 = x_range
    x1 = x1 if x1 > x0 else x0 + 1
    if y_range is None:
        ys = np.concatenate([s[1] for s in xs]) if xs else np.array([0.0, 1.0])
        ys = ys[ys > 0] if log_y else ys
        ys = ys if len(ys) else np.array([1.0])
        y0, y1 = float(ys.min()), float(ys.max())
        y0, y1 = (math.log10(y0), math.log10(y1)) if log_y else (y0, y1)
        pad = max((y1 - y0) * 0.08, 0.05 if log_y else 1e-3)
        y0, y1 = y0 - pad, y1 + pad
    else:
        y0, y1 = y_range

    def to_px(x, y):
        y = np.log10(np.maximum(y, 1e-12)) if log_y else y
        px = left + (np.asarray(x) - x0) / (x1 - x0) * pw
        py = top + ph - (np.asarray(y) - y0) / (y1 - y0) * ph
        return np.stack([px, py], -1)

    font, grey = cv2.FONT_HERSHEY_SIMPLEX, (150, 150, 150)
    if log_y:  # 1, 2, 5 x 10^k inside the range (plain ticks of log10 when fewer than two fit)
        decades = range(math.floor(y0), math.ceil(y1) + 1)
        y_ticks = [math.log10(m * 10.0**k) for k in decades for m in (1, 2, 5)]
        y_ticks = [t for t in y_ticks if y0 <= t <= y1]
        y_ticks = y_ticks if len(y_ticks) >= 2 else _nice_ticks(y0, y1)
    else:
        y_ticks = _nice_ticks(y0, y1)
    for t in y_ticks:
        py = int(round(top + ph - (t - y0) / (y1 - y0) * ph))
        cv2.line(img, (left, py), (left + pw, py), (230, 230, 230), 1)
        label = f"{10 ** t:.3g}" if log_y else f"{t:g}"
        cv2.putText(img, label, (4, py + 4), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    for t in _nice_ticks(x0, x1):
        px = int(round(left + (t - x0) / (x1 - x0) * pw))
        cv2.line(img, (px, top), (px, top + ph), (235, 235, 235), 1)
        cv2.putText(img, f"{t:g}", (px - 12, top + ph + 16), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), grey, 1)
    cv2.putText(img, title, (left, 20), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, x_label, (left + pw // 2 - 4 * len(x_label), h - 8), font, 0.4, (60, 60, 60), 1,
                cv2.LINE_AA)
    for i, (x, y, label, rgb, dashed) in enumerate(series):
        colour = tuple(int(c) for c in rgb)
        ly = top + 14 + 18 * i
        if dashed:
            for seg in range(3):
                cv2.line(img, (left + pw + 10 + 8 * seg, ly), (left + pw + 14 + 8 * seg, ly), colour, 2)
        else:
            cv2.line(img, (left + pw + 10, ly), (left + pw + 32, ly), colour, 2)
        cv2.putText(img, label, (left + pw + 38, ly + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        if not len(x):
            continue
        pts = np.round(to_px(x, y)).astype(np.int32)
        if len(pts) == 1:
            cv2.circle(img, tuple(int(v) for v in pts[0]), 3, colour, -1)
        for a, b in zip(pts[:-1], pts[1:]):
            if dashed:
                n = max(int(np.hypot(*(b - a)) // 8), 1)
                for k in range(0, n, 2):
                    p = a + (b - a) * k / n
                    q = a + (b - a) * min(k + 1, n) / n
                    cv2.line(img, tuple(int(v) for v in p), tuple(int(v) for v in q), colour, 2, cv2.LINE_AA)
            else:
                cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), colour, 2, cv2.LINE_AA)
        if not dashed and len(pts) <= 40:
            for p in pts:
                cv2.circle(img, tuple(int(v) for v in p), 3, colour, -1, cv2.LINE_AA)
    return img


def render_log(records: dict[str, list[dict]]) -> np.ndarray:
    """The pictures of a run's log: training loss (and validation loss) on a log scale; the eval curves
    (%) below when the log has any."""
    train, val, evals = records.get("train", []), records.get("val", []), records.get("eval", [])
    steps = [r["step"] for r in (*train, *val, *evals)]
    x_range = (0.0, float(max(steps) if steps else 1))
    loss = [(*_series(train, "total"), "train loss", (31, 119, 180), False)]
    if any("total" in r for r in val):
        loss.append((*_series(val, "total"), "val loss", (214, 39, 40), False))
    elif any("SF" in r for r in val):  # fine-tuning validates SF-all (%)
        loss.append((*_series(val, "SF"), "val SF-all (%)", (214, 39, 40), True))
    panels = [chart(loss, title="loss (log scale)", x_range=x_range, log_y=True)]
    def curves(spec):  # the curves of ``spec`` that the log holds
        return [(*_series(evals, key), label, rgb, dashed) for key, label, rgb, dashed in spec
                if any(key in r for r in evals)]

    if evals:
        panels.append(chart(curves(EVAL_CURVES), title="KITTI devkit outliers (occ GT, %), held-out images",
                            x_range=x_range, y_range=(0.0, 100.0)))
        if fg := curves(FG_CURVES):
            panels.append(chart(fg, title="the moving objects: fg outliers (occ GT, %), held-out images",
                                x_range=x_range, y_range=(0.0, 100.0)))
    return np.concatenate(panels, axis=0)


def plot_log(log_path: str | Path, out: str | Path) -> Path:
    """Draw ``train_log.jsonl`` (see ``render_log``) into ``out`` (PNG, atomic)."""
    records = read_log(log_path)
    if not records.get("train") and not records.get("eval"):
        raise ValueError(f"{log_path}: no train or eval records to plot")
    write_png(out, render_log(records))
    return Path(out)
