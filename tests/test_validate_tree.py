"""Validate stage: tiny KITTI-like trees with injected defects, all reported at once with their paths."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mmsf.commands import validate as validate_cmd
from mmsf.data.acquire.validate import read_drive_list, read_split_drives, validate_drives
from mmsf.data.formats.kitti_raw import write_calib_cam_to_cam

W, H = 96, 32
K = np.array([[100.0, 0, 48], [0, 100.0, 16], [0, 0, 1]])
D1, D2 = "2011_09_26", "2011_09_28"


def frame(seed: int, w: int = W, h: int = H) -> bytes:
    img = np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    return cv2.imencode(".png", img)[1].tobytes()


def make_drive(root: Path, date: str, number: int, frames: int = 3) -> Path:
    drive = root / date / f"{date}_drive_{number:04d}_sync"
    for cam in ("image_02", "image_03"):
        (drive / cam / "data").mkdir(parents=True)
        for i in range(frames):
            (drive / cam / "data" / f"{i:010d}.png").write_bytes(frame(i))
        stamps = "".join(f"2011-09-26 13:02:25.{i:09d}\n" for i in range(frames))
        (drive / cam / "timestamps.txt").write_text(stamps)
    return drive


@pytest.fixture
def tree(tmp_path) -> Path:
    root = tmp_path / "raw"
    for date in (D1, D2):
        write_calib_cam_to_cam(root / date / "calib_cam_to_cam.txt", k=K, baseline=0.54, image_size=(W, H))
    for n in range(1, 7):
        make_drive(root, D1, n)
    make_drive(root, D2, 1)
    return root


def name(date: str, n: int) -> str:
    return f"{date}_drive_{n:04d}_sync"


def inject_defects(root: Path) -> dict[str, tuple[str, str]]:
    """One defect per drive: drive -> (path that must be reported, words of its problem)."""
    d = {n: root / D1 / name(D1, n) for n in range(1, 7)}
    (d[2] / "image_02" / "data" / "0000000001.png").unlink()
    png = d[3] / "image_03" / "data" / "0000000002.png"
    png.write_bytes(png.read_bytes()[:200])
    wrong = d[4] / "image_02" / "data" / "0000000000.png"
    wrong.write_bytes(frame(0, w=W + 2))
    stamps = d[5] / "image_03" / "timestamps.txt"
    stamps.write_text("".join(stamps.read_text().splitlines(keepends=True)[:2]))
    extra = d[6] / "image_03" / "data" / "0000000003.png"
    extra.write_bytes(frame(3))
    calib = root / D2 / "calib_cam_to_cam.txt"
    calib.write_text("".join(line + "\n" for line in calib.read_text().splitlines()
                             if not line.startswith("P_rect_03")))
    return {
        name(D1, 2): (str(d[2] / "image_02" / "data" / "0000000001.png"), "missing frame (image_03 has it)"),
        name(D1, 3): (str(png), "cannot decode"),
        name(D1, 4): (str(wrong), f"size {W + 2}x{H}, expected {W}x{H}"),
        name(D1, 5): (str(stamps), "2 lines for 3 frames"),
        name(D1, 6): (str(d[6] / "image_02" / "data" / "0000000003.png"), "missing frame (image_03 has it)"),
        name(D2, 1): (str(calib), "missing calibration key 'P_rect_03'"),
    }


def test_clean_tree_is_ok(tree):
    report = validate_drives(root=tree, drives=[name(D1, 1), name(D2, 1)], jobs=2, progress=False)
    assert report["ok"] and report["problems"] == []
    assert report["drives"][name(D1, 1)] == {"frames": 3, "problems": []}
    assert report["num_frames_checked"] == 12


def test_every_defect_is_reported_with_its_path(tree):
    expected = inject_defects(tree)
    drives = [name(D1, n) for n in range(1, 7)] + [name(D2, 1), name(D1, 9)]
    report = validate_drives(root=tree, drives=drives, jobs=2, progress=False)
    assert not report["ok"]
    assert report["drives"][name(D1, 1)]["problems"] == []  # untouched drive (no velodyne/oxts: fine)
    for drive, (path, words) in expected.items():
        problems = report["drives"][drive]["problems"]
        assert any(p["path"] == path and words in p["problem"] for p in problems), (drive, problems)
        assert {"drive": drive, **next(p for p in problems if p["path"] == path)} in report["problems"]
    counts = [p for p in report["drives"][name(D1, 6)]["problems"] if "frame counts differ" in p["problem"]]
    assert counts == [{"path": str(tree / D1 / name(D1, 6)), "problem":
                       "frame counts differ: image_02 has 3, image_03 has 4"}]
    missing = report["drives"][name(D1, 9)]
    assert missing["problems"] == [{"path": str(tree / D1 / name(D1, 9)), "problem": "drive folder missing"}]
    assert len(report["problems"]) == sum(len(r["problems"]) for r in report["drives"].values())
    # Nothing spurious: one problem per defect, plus the count mismatches and drive 6's short timestamps.
    assert len(report["problems"]) == 10


def run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    validate_cmd.add_arguments(parser)
    return validate_cmd.run(parser.parse_args(argv))


def test_cli_lists_split_and_exit_code(tree, tmp_path, capsys):
    lst = tmp_path / "train.txt"
    lst.write_text(f"# scene list\n{name(D1, 1)}\n\n{D1}/{name(D1, 2)}\n")
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": [name(D1, 3)], "val": [f"{D2}_drive_0001"], "seed": 1}))
    assert read_drive_list(lst) == [name(D1, 1), name(D1, 2)]
    assert read_split_drives(split) == [name(D1, 3), name(D2, 1)]
    report_path = tmp_path / "out" / "report.json"
    argv = ["--root", str(tree), "--report", str(report_path), "--no-progress"]
    assert run_cli(argv + ["--drives", str(lst), "--split", str(split)]) == 0
    assert json.loads(report_path.read_text())["ok"]
    inject_defects(tree)
    assert run_cli(argv + ["--drives", str(lst), "--split", str(split)]) == 1
    report = json.loads(report_path.read_text())  # written although the stage failed
    assert not report["ok"] and sorted(report["drives"]) == sorted([name(D1, n) for n in (1, 2, 3)]
                                                                    + [name(D2, 1)])
    out = capsys.readouterr().out
    assert f"FAIL {name(D1, 2)}" in out and "0000000001.png: missing frame" in out
    bad = tmp_path / "bad.txt"
    bad.write_text("2011_09_26_drive_1\n")
    with pytest.raises(ValueError, match=rf"{bad}:1: '2011_09_26_drive_1' is not a KITTI raw drive name"):
        run_cli(argv + ["--drives", str(bad)])
    with pytest.raises(ValueError, match="needs keys 'train' and 'val'"):
        split.write_text(json.dumps({"train": []}))
        run_cli(argv + ["--split", str(split)])
