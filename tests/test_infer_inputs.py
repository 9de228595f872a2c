"""``mmsf infer`` input errors name the input, and a killed run leaves no predictions.h5."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

from mmsf.commands import infer
from mmsf.inference import sources
from mmsf.models import build_model
from mmsf.models.checkpoint import save_checkpoint

TINY = dict(encoder_channels=(8, 8, 8, 8, 8), trunk_channels=(8, 8, 8), head_channels=(8, 8),
            max_displacement=1)
HW = (32, 64)


def run_command(module, argv):
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.run(parser.parse_args(argv))


def write_frames(folder: Path, count: int, hw=HW, seed=0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(count):
        assert cv2.imwrite(str(folder / f"{i:04d}.png"), rng.integers(0, 256, (*hw, 3), dtype=np.uint8))
    return folder


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.ckpt"
    save_checkpoint(path, model=build_model("mmsf", **TINY), extra={"config": {"val_data": {"height": 32,
                                                                                           "width": 64}}})
    return path


def _infer(ckpt, images, out, *extra):
    return run_command(infer, ["--checkpoint", str(ckpt), "--images", str(images), "--out", str(out),
                               "--device", "cpu", "--quiet", "--no-flip-pp", *extra])


@pytest.mark.parametrize("value", ["nan,50,32,16", "50,inf,32,16", "-50,50,32,16", "50,50,0,16",
                                   "50,50,32,-1", "50,50,32"])
def test_bad_intrinsics_are_errors_naming_the_value(ckpt, tmp_path, value):
    seq = write_frames(tmp_path / "seq", 3)
    with pytest.raises(ValueError, match=r"--intrinsics '" + value.replace(".", r"\.") + "'"):
        _infer(ckpt, seq, tmp_path / "out", f"--intrinsics={value}")
    assert not (tmp_path / "out" / "predictions.h5").exists()


def test_too_few_frames_per_mode(ckpt, tmp_path):
    two = write_frames(tmp_path / "two", 2)
    with pytest.raises(ValueError, match=r"two: found 2 frame\(s\), need at least 3"):
        _infer(ckpt, two, tmp_path / "o")
    four = write_frames(tmp_path / "four", 4)
    with pytest.raises(ValueError, match=r"four: found 4 frame\(s\), need at least 5 for --mode window"):
        _infer(ckpt, four, tmp_path / "o", "--mode", "window")
    assert _infer(ckpt, four, tmp_path / "o4", "--mode", "stream", "--h5-compression", "lzf") == 0
    with h5py.File(tmp_path / "o4" / "predictions.h5", "r") as f:  # frames 1 and 2 get results
        assert list(f["frame_index"][:]) == [1, 2] and f["depth"].compression == "lzf"


def test_video_with_too_few_frames_and_unreadable_inputs(ckpt, tmp_path):
    video = tmp_path / "short.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, HW[::-1])
    for i in range(2):
        writer.write(np.full((*HW, 3), 40 * i, np.uint8))
    writer.release()
    with pytest.raises(ValueError, match=r"short\.avi: found 2 frame\(s\), need at least 3"):
        _infer(ckpt, video, tmp_path / "o")
    (tmp_path / "notavideo.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(ValueError, match=r"notavideo\.mp4: cannot open as a video"):
        _infer(ckpt, tmp_path / "notavideo.mp4", tmp_path / "o")
    seq = write_frames(tmp_path / "broken", 6)
    (seq / "0004.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with pytest.raises(ValueError, match=r"broken/0004\.png: cannot decode image"):
        _infer(ckpt, seq, tmp_path / "o5")
    assert not (tmp_path / "o5" / "predictions.h5").exists()
    assert list((tmp_path / "o5").glob(".predictions.h5.*")) == []  # an error removes the partial file


def test_frames_of_different_sizes_name_the_frame(ckpt, tmp_path):
    seq = write_frames(tmp_path / "mixed", 6)
    cv2.imwrite(str(seq / "0003.png"), np.zeros((HW[0] + 2, HW[1], 3), np.uint8))
    with pytest.raises(ValueError, match=r"mixed: frame 0003\.png has size \(34, 64\), expected \(32, 64\) "
                                         r"like the first frame 0000\.png"):
        _infer(ckpt, seq, tmp_path / "o")


def test_height_without_width_and_bad_reset(ckpt, tmp_path):
    seq = write_frames(tmp_path / "seq", 3)
    with pytest.raises(ValueError, match="both --height and --width"):
        _infer(ckpt, seq, tmp_path / "o", "--height", "64")
    with pytest.raises(ValueError, match="--reset-every must be >= 0"):
        _infer(ckpt, seq, tmp_path / "o", "--reset-every", "-1")
    assert sources.MIN_FRAMES == {"stream": 3, "window": 5}


def test_kill_9_mid_run_leaves_no_predictions_file(ckpt, tmp_path):
    seq = write_frames(tmp_path / "long", 400, hw=(32, 64))
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-m", "mmsf", "infer", "--checkpoint", str(ckpt), "--images",
                             str(seq), "--out", str(out), "--device", "cpu", "--quiet", "--no-flip-pp",
                             "--intrinsics", "50,50,32,16"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    # wait until the run has written a few frames to its temporary file, then kill it hard
    while time.monotonic() < deadline and proc.poll() is None:
        tmp = list(out.glob(".predictions.h5.*.tmp")) if out.exists() else []
        if tmp and tmp[0].stat().st_size > 200_000:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.kill()
    proc.wait()
    assert not (out / "predictions.h5").exists()
    assert len(list(out.glob(".predictions.h5.*.tmp"))) == 1
