"""The predictions HDF5 writer/reader (mmsf.inference.predictions_h5): layout, crash safety, odd frames."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from mmsf.inference import predictions_h5


def _frame(rng, h=12, w=20, name="f"):
    return {
        "disparity": rng.random((h, w), dtype=np.float32) * 50,
        "depth": rng.random((h, w), dtype=np.float32) * 80,
        "sceneflow": rng.standard_normal((h, w, 3)).astype(np.float32),
        "optical_flow": rng.standard_normal((h, w, 2)).astype(np.float32),
        "valid": rng.random((h, w)) > 0.3,
        "frame_names": name,
    }


def test_writer_layout_read_back_with_plain_h5py(tmp_path):
    rng = np.random.default_rng(0)
    frames = [_frame(rng, name=f"{i:06d}.png") for i in range(3)]
    k = np.array([[100.0, 0, 10], [0, 100, 6], [0, 0, 1]])
    path = tmp_path / "predictions.h5"
    with predictions_h5.PredictionWriter(path, attrs={"intrinsics": k, "preset": "mmsf",
                                                      "network_hw": (64, 208), "extra": {"a": 1}}) as writer:
        for f in frames:
            writer.append(f)
        assert not path.exists()  # only the temporary file while writing
    assert sorted(p.name for p in tmp_path.iterdir()) == ["predictions.h5"]
    with h5py.File(path, "r") as f:
        assert f["disparity"].shape == (3, 12, 20) and f["disparity"].dtype == np.float32
        assert f["sceneflow"].shape == (3, 12, 20, 3) and f["sceneflow"].chunks == (1, 12, 20, 3)
        assert f["sceneflow"].compression == "gzip" and f["sceneflow"].shuffle
        assert f["depth"].attrs["units"] == "m" and f["optical_flow"].attrs["units"] == "px"
        for i, fr in enumerate(frames):
            for key in ("disparity", "depth", "sceneflow", "optical_flow", "valid"):
                np.testing.assert_array_equal(f[key][i], fr[key])  # bit-exact through the direct chunks
        assert list(f["frame_names"].asstr()[:]) == ["000000.png", "000001.png", "000002.png"]
        np.testing.assert_array_equal(f.attrs["intrinsics"], k)
        assert f.attrs["preset"] == "mmsf" and list(f.attrs["network_hw"]) == [64, 208]
    with predictions_h5.open_predictions(path) as reader:
        assert len(reader) == 3 and reader.attrs["extra"] == {"a": 1}
        np.testing.assert_array_equal(reader[1]["sceneflow"], frames[1]["sceneflow"])
        assert reader[2]["frame_names"] == "000002.png"


@pytest.mark.parametrize("compression", ["lzf", None])
def test_other_compressions_read_back_exactly(tmp_path, compression):
    rng = np.random.default_rng(3)
    frames = [_frame(rng) for _ in range(2)]
    with predictions_h5.PredictionWriter(tmp_path / "p.h5", compression=compression) as writer:
        for f in frames:
            writer.append(f)
    with h5py.File(tmp_path / "p.h5", "r") as f:
        assert f["sceneflow"].compression == compression
        np.testing.assert_array_equal(f["sceneflow"][1], frames[1]["sceneflow"])
        np.testing.assert_array_equal(f["valid"][0], frames[0]["valid"])


def test_frames_of_different_sizes_are_padded_and_cropped_back(tmp_path):
    rng = np.random.default_rng(1)
    small, large = _frame(rng, 10, 18), _frame(rng, 12, 22)
    path = tmp_path / "p.h5"
    with predictions_h5.PredictionWriter(path) as writer:
        writer.append(small)
        writer.append(large)
    with predictions_h5.open_predictions(path) as reader:
        for i, fr in enumerate((small, large)):
            for key in ("disparity", "sceneflow", "valid"):
                np.testing.assert_array_equal(reader[i][key], fr[key])
    with h5py.File(path, "r") as f:
        assert f["disparity"].shape == (2, 12, 22)
        assert np.isnan(f["disparity"][0, 10:]).all()
        np.testing.assert_array_equal(f["image_size"][:], [[10, 18], [12, 22]])


def test_writer_errors_name_the_file(tmp_path):
    rng = np.random.default_rng(2)
    path = tmp_path / "p.h5"
    writer = predictions_h5.PredictionWriter(path)
    writer.append(_frame(rng))
    bad = _frame(rng)
    del bad["valid"]
    with pytest.raises(ValueError, match=r"p\.h5.*keys"):
        writer.append(bad)
    bad = _frame(rng)
    bad["sceneflow"] = bad["sceneflow"][..., :2]
    with pytest.raises(ValueError, match=r"p\.h5.*'sceneflow'"):
        writer.append(bad)
    writer.abort()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError, match="p.h5"):
        predictions_h5.open_predictions(path)
    (tmp_path / "x.h5").write_bytes(b"not hdf5")
    with pytest.raises(ValueError, match=r"x\.h5"):
        predictions_h5.open_predictions(tmp_path / "x.h5")


def test_killed_writer_leaves_no_final_file_and_a_readable_temporary(tmp_path):
    """kill -9 mid-run: nothing under the final name; the flushed temporary file holds the frames."""
    script = textwrap.dedent(f"""
        import os, sys, numpy as np
        from mmsf.inference import predictions_h5
        w = predictions_h5.PredictionWriter({str(tmp_path / 'predictions.h5')!r}, attrs={{"preset": "mmsf"}})
        for i in range(3):
            w.append({{"depth": np.full((8, 16), i, np.float32), "frame_names": str(i)}})
        print("ready", flush=True)
        sys.stdin.readline()  # killed while waiting here
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "ready"
    proc.kill()
    proc.wait()
    assert not (tmp_path / "predictions.h5").exists()
    (tmp,) = tmp_path.glob(".predictions.h5.*.tmp")
    with h5py.File(tmp, "r") as f:
        assert f["depth"].shape == (3, 8, 16)
        np.testing.assert_array_equal(f["depth"][2], 2)
