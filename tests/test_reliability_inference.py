"""Inference and evaluation refuse what would give a wrong picture or number with exit 0: a shard set
without ground truth given to evaluate, a checkpoint with non-finite weights given to export-kitti or
infer, an empty (0 % density) submission given to kitti-eval, absurd intrinsics, images too large to
decode; and they replace nothing silently and leave no temporary file behind."""

from __future__ import annotations

import json
import re

import pytest
import torch
from train_fixtures import HEIGHT, WIDTH, run_command, write_kitti_shards, write_raw_shards

from mmsf.models import build_model
from mmsf.models.checkpoint import save_checkpoint

TINY = dict(encoder_channels=(8, 8, 8, 8, 8), trunk_channels=(8, 8, 8), head_channels=(8, 8),
            max_displacement=1)


def _checkpoint(path, *, nan: bool = False):
    torch.manual_seed(0)
    model = build_model("mmsf", **TINY)
    if nan:
        with torch.no_grad():
            next(model.parameters()).view(-1)[0] = float("nan")
    save_checkpoint(path, model=model, extra={"config": {"val_data": {"height": HEIGHT, "width": WIDTH}}})
    return path


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("rel3")
    return {"root": root, "ckpt": _checkpoint(root / "model.ckpt"),
            "nan_ckpt": _checkpoint(root / "nan.ckpt", nan=True),
            "kitti": write_kitti_shards(root / "kitti", ids=[0, 1], num_shards=1),
            "raw": write_raw_shards(root / "raw", num_clips=2, num_shards=1)}


def _evaluate(world, data, out, *extra):
    return run_command("evaluate", ["--checkpoint", str(world["ckpt"]), "--data", str(data), "--device",
                                    "cpu", "--quiet", "--out", str(out), "--runtime-repeats", "0", *extra])


def test_evaluate_on_a_shard_set_without_ground_truth_names_it_and_its_kind(world, tmp_path):
    with pytest.raises(ValueError, match=rf"{world['raw']}: this shard set has no ground truth \(index.json "
                                         r"kind 'test-raw'"):
        _evaluate(world, world["raw"], tmp_path / "m.json")
    assert not (tmp_path / "m.json").exists()


def test_shard_frames_reads_the_index_through_the_validated_reader(world, tmp_path):
    from mmsf.evaluation import loading

    bad = tmp_path / "bad"
    bad.mkdir()
    index = json.loads((world["kitti"] / "index.json").read_text())
    (bad / "index.json").write_text(json.dumps({**index, "frames": "7,8,9"}))
    with pytest.raises(ValueError, match=rf"{bad}/index.json: field frames must be a list"):
        loading.shard_frames(bad)
    assert loading.shard_frames(world["kitti"]) == [7, 8, 9, 10, 11]


def test_export_kitti_refuses_non_finite_weights_before_writing(world, tmp_path):
    out = tmp_path / "submission"
    with pytest.raises(ValueError, match=rf"{world['nan_ckpt']}: non-finite weights \(NaN/inf\) in 1 "
                                         r"tensor\(s\): encoder\..*; export-kitti refuses"):
        run_command("export_kitti", ["--checkpoint", str(world["nan_ckpt"]), "--data", str(world["kitti"]),
                                     "--device", "cpu", "--quiet", "--out", str(out)])
    assert not out.exists()


def test_evaluate_scores_a_nan_checkpoint_but_says_so(world, tmp_path, caplog):
    import logging

    argv = ["--checkpoint", str(world["nan_ckpt"]), "--data", str(world["kitti"]), "--device", "cpu",
            "--quiet", "--out", str(tmp_path / "m.json"), "--runtime-repeats", "0", "--max-samples", "1"]
    with caplog.at_level(logging.WARNING):
        assert run_command("evaluate", argv) == 0
    assert "non-finite weights (NaN/inf) in 1 tensor(s)" in caplog.text


@pytest.fixture(scope="module")
def gt_tree(tmp_path_factory):
    from evalpred_fixtures import make_kitti2015_tree

    return make_kitti2015_tree(tmp_path_factory.mktemp("gt")) / "data_scene_flow" / "training"


def _submission(out, *, valid_share: float):
    import numpy as np
    from evalpred_fixtures import GT_HW, IDS

    from mmsf.evaluation.export import write_frame_estimate
    from mmsf.evaluation.metrics import FrameEstimate

    disp = np.full(GT_HW, 10.0, np.float32)
    disp[:, int(GT_HW[1] * valid_share):] = np.nan
    flow = np.stack([disp * 0, disp * 0], -1)
    for idx in IDS:
        write_frame_estimate(out, idx, FrameEstimate(disp_0=disp, disp_0_valid=np.isfinite(disp), disp_1=disp,
                                                     disp_1_valid=np.isfinite(disp), flow=flow,
                                                     flow_valid=np.isfinite(flow).all(-1)))
    return out


def test_kitti_eval_refuses_an_empty_submission_unless_allowed(gt_tree, tmp_path, caplog):
    import logging

    empty = _submission(tmp_path / "empty", valid_share=0.0)
    out = tmp_path / "k.json"
    argv = ["--gt", str(gt_tree), "--pred", str(empty), "--out", str(out), "--quiet"]
    with pytest.raises(ValueError, match=rf"{empty}: the submission has no valid estimate in disp_0, disp_1, "
                                         r"flow \(density disp_0 0.00 %, disp_1 0.00 %, flow 0.00 %\)"):
        run_command("kitti_eval", argv)
    assert not out.exists()
    assert run_command("kitti_eval", [*argv, "--allow-empty"]) == 0
    summary = json.loads(out.read_text())
    assert summary["empty_submission"] is True and summary["density"] == 0.0
    half = _submission(tmp_path / "half", valid_share=0.5)
    with caplog.at_level(logging.WARNING):
        assert run_command("kitti_eval", ["--gt", str(gt_tree), "--pred", str(half), "--out", str(out),
                                          "--quiet"]) == 0
    assert re.search(r"half: density disp_0 [45]\d\.\d\d %", caplog.text)  # of the pixels with GT
    assert json.loads(out.read_text())["empty_submission"] is False
    bomb = half / "flow" / sorted(p.name for p in (half / "flow").iterdir())[0]
    bomb.write_bytes(_png_claiming(16000, 16000))  # a hostile submission file: refused on its header
    with pytest.raises(ValueError, match=rf"{bomb}: 16000x16000 px \(256.0 MP\) is more than the 64 MP"):
        run_command("kitti_eval", ["--gt", str(gt_tree), "--pred", str(half), "--out", str(out), "--quiet"])


def write_frames(folder, n: int, hw=(32, 64)):
    import cv2
    import numpy as np

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        assert cv2.imwrite(str(folder / f"{i:04d}.png"), rng.integers(0, 256, (*hw, 3), dtype=np.uint8))
    return folder


def _infer(ckpt, images, out, *extra):
    return run_command("infer", ["--checkpoint", str(ckpt), "--images", str(images), "--out", str(out),
                                 "--device", "cpu", "--quiet", "--no-flip-pp", *extra])


def test_infer_refuses_a_nan_checkpoint_naming_the_tensor(world, tmp_path):
    seq = write_frames(tmp_path / "seq", 3)
    with pytest.raises(ValueError, match=r"nan\.ckpt: non-finite weights \(NaN/inf\) in 1 tensor\(s\): "
                                         r"encoder\.\S+; infer refuses"):
        _infer(world["nan_ckpt"], seq, tmp_path / "out")
    assert not (tmp_path / "out" / "predictions.h5").exists()


@pytest.mark.parametrize("value,message", [
    ("1e300,1e300,32,16", r"fx=1e\+300, fy=1e\+300 px is not a focal length for 64x32 px images"),
    ("50,50,1e6,16", r"principal point cx=1e\+06 px lies far outside the 64x32 px images"),
    ("0.5,0.5,32,16", r"fx=0.5, fy=0.5 px is not a focal length"),
])
def test_infer_refuses_intrinsics_out_of_any_sane_range(world, tmp_path, value, message):
    seq = write_frames(tmp_path / "seq", 3)
    with pytest.raises(ValueError, match=rf"--intrinsics '{value.replace('+', '[+]')}': {message}"):
        _infer(world["ckpt"], seq, tmp_path / "out", f"--intrinsics={value}")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def _png_claiming(width: int, height: int) -> bytes:
    """A PNG whose IHDR says ``width`` x ``height`` (RGB, 8 bit), with one tiny IDAT of zeros."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 4096))
            + chunk(b"IEND", b""))


def test_image_header_sizes_match_the_decoder(tmp_path):
    import cv2
    import numpy as np

    from mmsf.data.formats.image_header import image_size

    image = np.random.default_rng(0).integers(0, 256, (37, 53, 3), dtype=np.uint8)
    for suffix in (".png", ".jpg", ".bmp", ".ppm", ".tif"):
        path = tmp_path / f"x{suffix}"
        assert cv2.imwrite(str(path), image)
        assert image_size(path.read_bytes()) == (53, 37), suffix
    assert image_size(b"GIF89a....") is None and image_size(b"\xff\xd8\xff") is None


def test_infer_refuses_an_image_too_large_to_decode_naming_it(world, tmp_path):
    seq = tmp_path / "bombs"
    seq.mkdir()
    for i in range(3):  # as a real 748 KB zero PNG would say: 16000 x 16000 px, 768 MB decoded
        (seq / f"{i:04d}.png").write_bytes(_png_claiming(16000, 16000))
    with pytest.raises(ValueError, match=rf"{seq}/0000.png: 16000x16000 px \(256.0 MP\) is more than the "
                                         r"64 MP an image may have; refusing to decode it"):
        _infer(world["ckpt"], seq, tmp_path / "out")
    small = write_frames(tmp_path / "small", 3, hw=(40, 60))  # 2400 px: over a cap of 0.002 MP
    with pytest.raises(ValueError, match=r"0000.png: 60x40 px \(0.0 MP\) is more than the 0.002 MP"):
        _infer(world["ckpt"], small, tmp_path / "out", "--max-megapixels", "0.002")
    assert not (tmp_path / "out" / "predictions.h5").exists()


def test_infer_refuses_to_replace_an_earlier_run_unless_told(world, tmp_path):
    import h5py

    seq = write_frames(tmp_path / "seq", 3)
    out = tmp_path / "out"
    assert _infer(world["ckpt"], seq, out, "--intrinsics", "50,50,32,16") == 0
    before = (out / "predictions.h5").read_bytes()
    with pytest.raises(ValueError, match=rf"{out}/predictions.h5: already there \(from an earlier run\); "
                                         r"pass --overwrite"):
        _infer(world["ckpt"], seq, out, "--intrinsics", "60,60,32,16")
    assert (out / "predictions.h5").read_bytes() == before
    assert _infer(world["ckpt"], seq, out, "--intrinsics", "60,60,32,16", "--overwrite") == 0
    with h5py.File(out / "predictions.h5", "r") as f:
        assert f.attrs["intrinsics"][0, 0] == 60 and f.attrs["frames_read"] == 3
        assert f.attrs["frames_expected"] == 3 and f.attrs["non_finite_pixels"] == 0


def test_infer_on_a_video_that_ends_early_says_how_many_frames_it_read(world, tmp_path, caplog, capsys):
    import logging

    import cv2
    import h5py
    import numpy as np

    video = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 32))
    rng = np.random.default_rng(0)
    for _ in range(8):
        writer.write(rng.integers(0, 256, (32, 64, 3), dtype=np.uint8))
    writer.release()
    data = video.read_bytes()
    video.write_bytes(data[: int(len(data) * 0.7)])  # the header still announces 8 frames
    out = tmp_path / "out"
    argv = ["--checkpoint", str(world["ckpt"]), "--images", str(video), "--out", str(out), "--device", "cpu",
            "--no-flip-pp", "--mode", "stream"]
    with caplog.at_level(logging.WARNING):
        assert run_command("infer", argv) == 0
    read = len(h5py.File(out / "predictions.h5", "r")["frame_names"]) + 2  # stream: all but first and last
    assert 3 <= read < 8
    assert f"v.avi: the video ended after {read} of the 8 frames its container announces" in caplog.text
    assert f"of {read} frame(s), the input announced 8" in capsys.readouterr().out
    with h5py.File(out / "predictions.h5", "r") as f:
        assert f.attrs["frames_read"] == read and f.attrs["frames_expected"] == 8


def test_a_killed_writers_temporary_file_is_swept_and_a_live_ones_kept(tmp_path):
    import subprocess
    import sys

    import numpy as np

    from mmsf.inference.predictions_h5 import PredictionWriter
    from mmsf.utils.liveness import holder_token, origin

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    dead_tmp = tmp_path / f".predictions.h5.{holder_token(int(dead.stdout))}.abc123.tmp"
    live_tmp = tmp_path / f".predictions.h5.{holder_token(1)}.def456.tmp"  # pid 1 exists
    other = "0" * 12 if origin() != "0" * 12 else "1" * 12  # another host / boot / PID namespace
    foreign_tmp = tmp_path / f".predictions.h5.{int(dead.stdout)}.{other}.x.tmp"
    old_style = tmp_path / ".predictions.h5.q1w2e3.tmp"  # an older version's name: no holder to check
    for path in (dead_tmp, live_tmp, foreign_tmp, old_style):
        path.write_bytes(b"partial")
    with PredictionWriter(tmp_path / "predictions.h5") as writer:
        writer.append({"depth": np.zeros((2, 3), np.float32)})
    assert not dead_tmp.exists() and live_tmp.exists() and foreign_tmp.exists() and old_style.exists()
    assert (tmp_path / "predictions.h5").is_file()


def test_sigterm_during_evaluate_leaves_no_temporary_file(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    data = write_kitti_shards(tmp_path / "kitti", ids=list(range(40)), num_shards=1)
    ckpt = _checkpoint(tmp_path / "model.ckpt")
    out = tmp_path / "eval"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-m", "mmsf", "evaluate", "--checkpoint", str(ckpt), "--data",
                             str(data), "--out", str(out / "metrics.json"), "--device", "cpu", "--quiet",
                             # the timing of the first batch keeps the run busy once its temporary file
                             # exists, so the signal cannot come after a run that already finished
                             "--runtime-repeats", "100000", "--save-predictions", str(out / "pred.h5")],
                            env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if out.exists() and list(out.glob(".pred.h5.*.tmp")):
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before it could be terminated"
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 143, stderr[-2000:]
    assert list(out.iterdir()) == []  # neither the predictions, their temporary file, nor the metrics


def test_a_sigterm_inside_a_deferred_block_is_raised_when_the_block_ends():
    # h5py turns an exception raised inside its attribute write into a TypeError: the writer holds
    # SIGTERM back over those calls, and the run still ends with Terminated (exit status 143).
    import os
    import signal

    import pytest

    from mmsf.utils.signals import Terminated, sigterm_deferred, sigterm_raises

    reached = []
    with sigterm_raises(), pytest.raises(Terminated) as caught, sigterm_deferred():
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(1000):  # the handler has run by now (bytecode boundaries) and only recorded it
            pass
        reached.append("end of block")
    assert reached == ["end of block"] and caught.value.code == 143
