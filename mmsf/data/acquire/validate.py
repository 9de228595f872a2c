"""Validate stage: prove that every drive a split needs is complete and readable.

Checked per drive (tree drawn in :mod:`mmsf.data.formats.kitti_raw`):

* ``<root>/<date>/calib_cam_to_cam.txt`` parses (P_rect_02, P_rect_03, S_rect_02);
* ``image_02/data`` and ``image_03/data`` hold the same frames, 0-based, contiguous, 10-digit names;
* ``image_02/timestamps.txt`` and ``image_03/timestamps.txt`` exist with one line per frame;
* every frame decodes (cv2, in a thread pool: decoding releases the GIL) at the date's size S_rect_02.

Upstream gaps that do not matter here (velodyne, oxts, image_00/01 of some drives) are not
looked at. All problems are collected, each with its path, instead of stopping at the first.
Report (JSON)::

    {"ok": bool, "root": str, "num_drives": int, "num_frames_checked": int,
     "drives": {name: {"frames": int, "problems": [{"path": str, "problem": str}, ...]}},
     "problems": [{"drive": str, "path": str, "problem": str}, ...]}   # all of them, flat
"""

from __future__ import annotations

import os
import re
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from tqdm import tqdm

from mmsf.data.formats.kitti_raw import (
    DRIVE_RE,
    FRAME_RE,
    Calibration,
    decode_image,
    drive_date,
    parse_calib_cam_to_cam,
    read_timestamps,
)
from mmsf.utils.io import read_json, read_lines

CAMERAS = ("image_02", "image_03")
_SHORT_DRIVE_RE = re.compile(DRIVE_RE.pattern.replace("_sync$", "$"))  # lists that omit "_sync"


def _problem(path: Path, message: str) -> dict[str, str]:
    # kitti_raw errors start with the path; the report has the path in its own field.
    message = message.removeprefix(f"{path}: ")
    return {"path": str(path), "problem": message}


def normalize_drive_name(text: str, *, source: str) -> str:
    """``2011_09_26_drive_0001_sync``; also accepts ``<date>/<name>`` and names without ``_sync``."""
    name = text.strip().rstrip("/").rsplit("/", 1)[-1]
    if _SHORT_DRIVE_RE.match(name):
        name += "_sync"
    if not DRIVE_RE.match(name):
        raise ValueError(f"{source}: {text.strip()!r} is not a KITTI raw drive name "
                         "(<date>_drive_<NNNN>_sync)")
    return name


def read_drive_list(path: str | Path) -> list[str]:
    """Drive names of a scene list: one per line; blank lines and ``#`` comments ignored."""
    path = Path(path)
    lines = read_lines(path, what="drive list")
    return [normalize_drive_name(line, source=f"{path}:{n}") for n, line in enumerate(lines, 1)
            if line.strip() and not line.lstrip().startswith("#")]


def read_split_drives(path: str | Path) -> list[str]:
    """The drives of a split JSON (keys ``train`` and ``val``: lists of drive names)."""
    split = read_json(path)
    if not isinstance(split, dict) or not all(isinstance(split.get(k), list) for k in ("train", "val")):
        raise ValueError(f"{path}: a split JSON needs keys 'train' and 'val' holding lists of drive names")
    return [normalize_drive_name(str(n), source=f"{path} [{key}]")
            for key in ("train", "val") for n in split[key]]


def _list_frames(data_dir: Path, problems: list) -> dict[int, Path]:
    frames: dict[int, Path] = {}
    if not data_dir.is_dir():
        problems.append(_problem(data_dir, "image folder missing"))
        return frames
    for p in sorted(data_dir.iterdir()):
        m = FRAME_RE.match(p.name)
        if not m:
            continue  # stray files (e.g. editor backups) are not frames
        idx = int(m.group(1))
        if idx in frames:
            problems.append(_problem(p, f"frame {idx} exists twice ({frames[idx].name} and {p.name})"))
        frames[idx] = p
    return frames


def _check_structure(drive_dir: Path, problems: list) -> tuple[int, list[Path]]:
    """Frame lists and timestamps of both cameras; returns (frames of the drive, paths to decode)."""
    cams = {cam: _list_frames(drive_dir / cam / "data", problems) for cam in CAMERAS}
    expected = max((max(f) + 1 for f in cams.values() if f), default=0)
    ext = next((p.suffix for f in cams.values() for p in f.values()), ".png")  # name missing frames alike
    for cam, frames in cams.items():
        other, data_dir = [c for c in CAMERAS if c != cam][0], drive_dir / cam / "data"
        if not data_dir.is_dir():
            continue  # reported by _list_frames
        if not frames:
            problems.append(_problem(data_dir, "no frames"))
            continue
        for i in range(expected):
            if i not in frames:
                why = f"{other} has it" if i in cams[other] else f"gap in 0..{expected - 1}"
                problems.append(_problem(data_dir / f"{i:010d}{ext}", f"missing frame ({why})"))
    counts = {cam: len(f) for cam, f in cams.items()}
    if counts["image_02"] != counts["image_03"]:
        problems.append(_problem(drive_dir, f"frame counts differ: image_02 has {counts['image_02']}, "
                                            f"image_03 has {counts['image_03']}"))
    for cam in CAMERAS:
        if not (drive_dir / cam / "data").is_dir():
            continue  # the missing folder is the problem, not its timestamps
        stamps_path = drive_dir / cam / "timestamps.txt"
        try:
            stamps = read_timestamps(stamps_path)
        except FileNotFoundError:
            problems.append(_problem(stamps_path, "timestamps file missing"))
            continue
        own = max(cams[cam], default=-1) + 1  # that camera's frames: a gap is reported once, above
        if len(stamps) != own:
            problems.append(_problem(stamps_path, f"{len(stamps)} lines for {own} frames"))
    return expected, [p for frames in cams.values() for p in frames.values()]


def _check_frame(path: Path, size: tuple[int, int] | None, calib_path: Path) -> dict | None:
    try:
        image = decode_image(path.read_bytes(), str(path))
    except (OSError, ValueError) as exc:
        return _problem(path, str(exc))
    h, w = image.shape[:2]
    if size is not None and (w, h) != size:
        return _problem(path, f"size {w}x{h}, expected {size[0]}x{size[1]} (S_rect_02 of {calib_path})")
    return None


def validate_drives(*, root: str | Path, drives: list[str], jobs: int | None = None,
                    progress: bool = True) -> dict:
    """Check every drive in ``drives`` under ``root``; return the report (see module docstring)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: KITTI raw root is not a directory")
    calibs: dict[str, Calibration | dict] = {}
    drive_rows: dict[str, dict] = {}
    tasks: list[tuple[str, Path, tuple[int, int] | None, Path]] = []
    for name in dict.fromkeys(drives):
        problems: list[dict] = []
        date = drive_date(name)
        calib_path = root / date / "calib_cam_to_cam.txt"
        if date not in calibs:
            try:
                calibs[date] = parse_calib_cam_to_cam(calib_path)
            except (OSError, ValueError) as exc:
                calibs[date] = _problem(calib_path, str(exc))
        calib = calibs[date]
        if not isinstance(calib, Calibration):
            problems.append(calib)  # every drive of that date needs it: reported under each
        drive_dir = root / date / name
        frames, paths = 0, []
        if drive_dir.is_dir():
            frames, paths = _check_structure(drive_dir, problems)
        else:
            problems.append(_problem(drive_dir, "drive folder missing"))
        size = calib.image_size if isinstance(calib, Calibration) else None
        tasks += [(name, p, size, calib_path) for p in paths]
        drive_rows[name] = {"frames": frames, "problems": problems}
    workers = jobs or min(8, os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=workers) as pool, tqdm(
            total=len(tasks), unit="img", desc="validate", disable=not progress) as bar:
        for (name, *_), result in zip(tasks, pool.map(lambda t: _check_frame(*t[1:]), tasks)):
            bar.update(1)
            if result is not None:
                drive_rows[name]["problems"].append(result)
    flat = [{"drive": name, **p} for name, row in drive_rows.items() for p in row["problems"]]
    return {"ok": not flat, "root": str(root), "num_drives": len(drive_rows),
            "num_frames_checked": len(tasks), "drives": drive_rows, "problems": flat}


def summarize(report: dict, *, max_per_drive: int = 20) -> str:
    """Readable summary of a report: one line per drive, its problems below it."""
    broken = [n for n, row in report["drives"].items() if row["problems"]]
    lines = [f"validate: {report['num_drives']} drives, {report['num_frames_checked']} frames decoded under "
             f"{report['root']}: " + ("all OK" if report["ok"] else
                                      f"{len(report['problems'])} problems in {len(broken)} drives")]
    for name, row in report["drives"].items():
        lines.append(f"  {'FAIL' if row['problems'] else 'ok  '} {name} ({row['frames']} frames)")
        for p in row["problems"][:max_per_drive]:
            lines.append(f"       {p['path']}: {p['problem']}")
        if len(row["problems"]) > max_per_drive:
            lines.append(f"       ... and {len(row['problems']) - max_per_drive} more (see the JSON report)")
    return "\n".join(lines)
