"""`mmsf synth-wsvd` through its command: the files it promises, the defect it names, its errors; and
`curate-wsvd --shards < 1`."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest

from mmsf.commands import curate_wsvd, synth_wsvd


def _run(module, *argv) -> int:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.run(parser.parse_args([str(a) for a in argv]))


def test_synth_wsvd_writes_videos_frames_and_manifests(tmp_path, capsys):
    out = tmp_path / "wsvd"
    assert _run(synth_wsvd, "--out", out, "--frames", 6, "--height", 32, "--width", 48, "--clean", 1,
                "--defects", "clean,swapped", "--codec", "mjpg", "--no-progress") == 0
    assert "2 stereo videos of 6 frames at 2 x 48x32 (both, mjpg)" in capsys.readouterr().out
    expected = json.loads((out / "expected.json").read_text())
    assert expected["videos"] == {"clean_0": {"defect": "clean", "filter": None},
                                  "swapped": {"defect": "swapped", "filter": "swapped"}}
    assert (expected["frames"], expected["height"], expected["width"]) == (6, 32, 48)
    clips = json.loads((out / "clips.json").read_text())
    assert clips == [{"video_id": v, "clips": [{"frames": list(range(6)), "label": 1}]}
                     for v in ("clean_0", "swapped")]
    for video in ("clean_0", "swapped"):
        capture = cv2.VideoCapture(str(out / "videos" / f"{video}.avi"))
        frames = []
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(frame)
        capture.release()
        assert len(frames) == 6 and frames[0].shape == (32, 96, 3)  # side by side: left | right
        names = sorted(p.name for p in (out / "frames" / "data" / video).iterdir())
        assert names == sorted(f"{t:06d}_{v}.jpg" for t in range(6) for v in "lr")
    # the swapped video is the clean drive with its views exchanged (same pixels, same JPEG bytes)
    data = out / "frames" / "data"
    for t in range(6):
        for view, other in (("l", "r"), ("r", "l")):
            swapped = (data / "swapped" / f"{t:06d}_{view}.jpg").read_bytes()
            assert swapped == (data / "clean_0" / f"{t:06d}_{other}.jpg").read_bytes(), (t, view)
    left = cv2.imread(str(data / "clean_0" / "000000_l.jpg"))
    right = cv2.imread(str(data / "clean_0" / "000000_r.jpg"))
    assert np.abs(left.astype(int) - right.astype(int)).mean() > 2  # two different views


def test_synth_wsvd_errors(tmp_path):
    with pytest.raises(ValueError, match=r"unknown defect\(s\) \['fog'\]"):
        _run(synth_wsvd, "--out", tmp_path / "a", "--defects", "blur,fog", "--no-progress")
    with pytest.raises(ValueError, match="need frames >= 2"):
        _run(synth_wsvd, "--out", tmp_path / "b", "--frames", 1, "--no-progress")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_curate_wsvd_refuses_fewer_than_one_shard(tmp_path):
    with pytest.raises(ValueError, match="--shards must be >= 1, got 0"):
        _run(curate_wsvd, "--videos", tmp_path, "--out", tmp_path / "o", "--report", tmp_path / "r.json",
             "--shards", 0)
    assert not (tmp_path / "o").exists()
