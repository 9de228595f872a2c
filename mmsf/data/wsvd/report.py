"""The curation report of ``mmsf curate-wsvd``: JSON (every clip, kept or dropped, which filter dropped
it, every measured value next to its threshold), a readable summary, and a contact sheet PNG (one
thumbnail per clip in a green (kept) or red (dropped) frame, with the reason written under it)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from mmsf.config import to_dict
from mmsf.data.wsvd.filters import COMPARISON, FILTER_ORDER
from mmsf.utils.io import atomic_path, atomic_write_json

GREEN, RED, GREY = (60, 180, 60), (40, 40, 210), (90, 90, 90)  # BGR
UNITS = {"resolution": "x min", "static_scene": "grey levels", "overlay": "of pixels", "blur": "lap. var",
         "stereo_matches": "inliers", "vertical": "px", "distortion": "px",
         "narrow_baseline": "of width", "swapped": "px", "too_short": "frames"}


def _round(value):
    return None if value is None else float(round(float(value), 4))


def clip_record(result) -> dict:
    measured = {}
    for name, (value, threshold) in result.measurements.items():
        measured[name] = {"value": _round(value), "threshold": _round(threshold),
                          "rule": COMPARISON.get(name, ">="), "unit": UNITS[name]}
    record = {"video_id": result.clip.video_id, "clip": result.clip.index, "label": result.clip.label,
              "listed_frames": len(result.clip.frames), "sampled_frames": len(result.sampled_frames),
              "status": "kept" if result.kept else "dropped", "dropped_by": result.dropped_by,
              "reason": reason(result), "measurements": measured, "crop": None if result.crop is None
              else list(result.crop), "source_size": None if result.source_size is None
              else list(result.source_size), "views_swapped": result.swapped,
              "samples": len(result.runs), "windows": sum(len(w) for _, _, w in result.runs),
              "error": result.error}
    return record


def reason(result) -> str:
    """One line: 'kept' (+ crop / swap notes) or '<filter>: <value> <op> <threshold> required'."""
    if result.kept:
        notes = []
        if result.crop is not None and tuple(result.crop) != (0, 0, *result.source_size):
            notes.append(f"cropped to {result.crop[2]}x{result.crop[3]}")
        if result.swapped:
            notes.append("views swapped")
        return "kept" + (f" ({', '.join(notes)})" if notes else "")
    name = result.dropped_by
    if name == "unreadable":
        return f"unreadable: {result.error}"
    value, threshold = result.measurements[name]
    if value is None:
        return f"{name}: not measurable (too few stereo matches)"
    op = COMPARISON.get(name, ">=")
    return f"{name}: {value:.4g} (needs {op} {threshold:.4g} {UNITS[name]})"


def build_report(results: list, cfg, *, num_samples: int, inputs: dict) -> dict:
    clips = [clip_record(r) for r in results]
    dropped = Counter(r.dropped_by for r in results if not r.kept)
    return {"source": "wsvd", "inputs": inputs, "config": to_dict(cfg),
            "num_videos": len({r.clip.video_id for r in results}), "num_clips": len(results),
            "kept_clips": sum(r.kept for r in results), "num_samples": num_samples,
            "num_windows": sum(c["windows"] for c in clips),
            "dropped_by": {k: dropped[k] for k in ("unreadable", "too_short", *FILTER_ORDER)
                           if dropped[k]},
            "clips": clips}


def summary_text(report: dict) -> str:
    lines = [f"curate-wsvd: {report['kept_clips']} of {report['num_clips']} clips kept "
             f"({report['num_videos']} videos) -> {report['num_samples']} samples, "
             f"{report['num_windows']} {report['config']['clip_length']}-frame sequences"]
    width = max([len(f"{c['video_id']}/{c['clip']}") for c in report["clips"]] + [10])
    for c in report["clips"]:
        mark = "KEEP" if c["status"] == "kept" else "DROP"
        lines.append(f"  {mark}  {c['video_id'] + '/' + str(c['clip']):<{width}}  {c['reason']}")
    if report["dropped_by"]:
        lines.append("  dropped by: " + ", ".join(f"{k} {v}" for k, v in report["dropped_by"].items()))
    return "\n".join(lines)


def contact_sheet(results: list, *, columns: int = 6) -> np.ndarray:
    """BGR uint8 picture: a tile per clip (thumbnail, green/red frame, id, reason)."""
    tile_w, thumb_h, text_h, pad = 180, 120, 58, 6  # text: id, filter, up to 2 lines of value
    rows = max(1, -(-len(results) // columns))
    cols = min(columns, max(1, len(results)))
    sheet = np.full((rows * (thumb_h + text_h + 2 * pad), cols * (tile_w + 2 * pad), 3), 255, np.uint8)
    for i, r in enumerate(results):
        y, x = (i // columns) * (thumb_h + text_h + 2 * pad) + pad, (i % columns) * (tile_w + 2 * pad) + pad
        colour = GREEN if r.kept else RED
        cv2.rectangle(sheet, (x, y), (x + tile_w - 1, y + thumb_h - 1), GREY, -1)
        if r.thumbnail is not None:
            scale = min((tile_w - 8) / r.thumbnail.shape[1], (thumb_h - 8) / r.thumbnail.shape[0])
            tw, th = max(1, int(r.thumbnail.shape[1] * scale)), max(1, int(r.thumbnail.shape[0] * scale))
            oy, ox = y + (thumb_h - th) // 2, x + (tile_w - tw) // 2
            sheet[oy:oy + th, ox:ox + tw] = cv2.resize(r.thumbnail, (tw, th), interpolation=cv2.INTER_AREA)
        cv2.rectangle(sheet, (x, y), (x + tile_w - 1, y + thumb_h - 1), colour, 4)
        label = f"{r.clip.video_id}/{r.clip.index}"
        cv2.putText(sheet, label[:28], (x, y + thumb_h + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
        head, _, tail = reason(r).partition(": ")  # "<filter>" / "<value> (needs ...)"
        for j, line in enumerate([head, *_wrap(tail, width=tile_w, scale=0.33)][:3]):
            cv2.putText(sheet, line, (x, y + thumb_h + 27 + 13 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.33,
                        colour, 1, cv2.LINE_AA)
    return sheet


def _wrap(text: str, *, width: int, scale: float) -> list[str]:
    """Greedy word wrap of ``text`` to lines at most ``width`` px wide in HERSHEY_SIMPLEX at ``scale``."""
    lines: list[str] = []
    for word in text.split():
        candidate = f"{lines[-1]} {word}" if lines else word
        if lines and cv2.getTextSize(candidate, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] <= width:
            lines[-1] = candidate
        else:
            lines.append(word)
    return lines


def sheet_path(report_path: Path) -> Path:
    return Path(report_path).with_suffix(".png")


def check_report_path(report_path: Path, out_dir: Path) -> None:
    """Refuse a report path that would lose output, before any work: it must end in ``.json`` (the
    contact sheet goes to the same name with ``.png``, so a ``.png`` report would be overwritten by
    it), must not be a folder, and must lie outside ``out_dir`` (the shard set replaces that folder
    whole). ValueError naming the path."""
    report_path, out_dir = Path(report_path), Path(out_dir)
    if report_path.suffix.lower() != ".json":
        raise ValueError(f"{report_path}: --report must be a .json file (the contact sheet is written "
                         f"beside it as {sheet_path(report_path).name}; give e.g. "
                         f"{report_path.with_suffix('.json')})")
    if report_path.is_dir():
        raise ValueError(f"{report_path}: --report is a folder; give a .json file")
    report, out = report_path.resolve(), out_dir.resolve()
    if report.is_relative_to(out):
        raise ValueError(f"{report_path}: --report lies inside --out {out_dir}, which the shard set "
                         f"replaces; put the report beside the shard folder instead")


def write_report(report: dict, results: list, report_path: Path) -> None:
    """The JSON report and the contact sheet beside it (``<report>.png``), both atomically."""
    atomic_write_json(report_path, report)
    with atomic_path(sheet_path(report_path), suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), contact_sheet(results)):
            raise RuntimeError(f"{sheet_path(report_path)}: cannot write the contact sheet")
