import numpy as np
import pytest

from mmsf.data.formats import kitti2015 as k15
from mmsf.data.formats import kitti_raw as kr


def test_disp_png_roundtrip_exact(tmp_path):
    rng = np.random.default_rng(0)
    disp = np.round(rng.uniform(0.5, 200, (9, 13)) * 256) / 256
    valid = rng.random((9, 13)) > 0.3
    k15.write_disp_png(tmp_path / "d.png", disp, valid)
    got, got_valid = k15.read_disp_png(tmp_path / "d.png")
    assert np.array_equal(got_valid, valid)
    assert np.array_equal(got[valid], disp[valid].astype(np.float32))
    assert np.all(got[~valid] == 0)


def test_tiny_valid_disparity_is_not_invalid():
    data = k15.encode_disp_png(np.full((2, 2), 0.001), np.ones((2, 2), bool))
    d, v = k15.decode_disp_png(data, "x")
    assert v.all() and np.allclose(d, 1 / 256)


def test_flow_png_roundtrip_exact_and_channel_order(tmp_path):
    import cv2

    rng = np.random.default_rng(1)
    flow = np.round(rng.uniform(-300, 300, (6, 8, 2)) * 64) / 64
    valid = rng.random((6, 8)) > 0.5
    k15.write_flow_png(tmp_path / "f.png", flow, valid)
    got, got_valid = k15.read_flow_png(tmp_path / "f.png")
    assert np.array_equal(got_valid, valid)
    assert np.array_equal(got, flow.astype(np.float32))
    raw = cv2.imread(str(tmp_path / "f.png"), cv2.IMREAD_UNCHANGED)
    # cv2 gives BGR: [..., 2] is u (stored in the R channel on disk)
    assert raw[0, 0, 2] == int(flow[0, 0, 0] * 64 + 2**15)
    assert raw[0, 0, 0] == int(valid[0, 0])


def test_flow_values_clip_not_wrap():
    data = k15.encode_flow_png(np.full((1, 1, 2), 5000.0))
    f, _ = k15.decode_flow_png(data, "x")
    assert np.allclose(f, (65535 - 2**15) / 64)


def test_obj_map_roundtrip(tmp_path):
    obj = np.zeros((4, 5), np.uint8)
    obj[1:3, 2:4] = 3
    k15.write_obj_map(tmp_path / "o.png", obj)
    assert np.array_equal(k15.read_obj_map(tmp_path / "o.png"), obj)


def test_malformed_pngs_name_the_file(tmp_path):
    good = k15.encode_disp_png(np.ones((5, 5)))
    (tmp_path / "trunc.png").write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="trunc.png"):
        k15.read_disp_png(tmp_path / "trunc.png")
    import cv2

    cv2.imwrite(str(tmp_path / "eight.png"), np.ones((3, 3), np.uint8))
    with pytest.raises(ValueError, match="eight.png: expected a 16-bit"):
        k15.read_disp_png(tmp_path / "eight.png")
    with pytest.raises(ValueError, match="channel"):
        k15.decode_flow_png(good, "disp_as_flow.png")
    with pytest.raises(FileNotFoundError, match="missing.png"):
        k15.read_flow_png(tmp_path / "missing.png")


def test_ids():
    assert len(k15.VALIDATION_IDS) == 40 and len(k15.TRAIN_IDS) == 160
    assert not set(k15.VALIDATION_IDS) & set(k15.TRAIN_IDS)


def test_calib_roundtrip(tmp_path):
    K = np.array([[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
    kr.write_calib_cam_to_cam(tmp_path / "calib_cam_to_cam.txt", k=K, baseline=0.54, image_size=(1242, 375))
    cal = kr.parse_calib_cam_to_cam(tmp_path / "calib_cam_to_cam.txt")
    assert np.allclose(cal.k_left, K) and np.allclose(cal.k_right, K)
    assert cal.baseline == pytest.approx(0.54)
    assert cal.image_size == (1242, 375)


def test_calib_errors_name_file_and_key(tmp_path):
    p = tmp_path / "calib_cam_to_cam.txt"
    p.write_text("calib_time: 09-Jan-2012 13:57:47\nP_rect_02: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(ValueError, match=r"calib_cam_to_cam.txt: missing calibration key 'P_rect_03'"):
        kr.parse_calib_cam_to_cam(p)
    p.write_text("P_rect_02: 1 2 3\n")
    with pytest.raises(ValueError, match="has 3 values"):
        kr.parse_calib_cam_to_cam(p)


def _make_drive(root, n=3, right_n=None, skip=None):
    import cv2

    d = root / "2011_09_26" / "2011_09_26_drive_0001_sync"
    for cam, count in (("image_02", n), ("image_03", right_n or n)):
        (d / cam / "data").mkdir(parents=True)
        for i in range(count):
            if i == skip:
                continue
            cv2.imwrite(str(d / cam / "data" / f"{i:010d}.png"), np.full((4, 6, 3), i, np.uint8))
        (d / cam / "timestamps.txt").write_text("\n".join(["2011-09-26 13:02:25.9"] * count) + "\n")
    return d


def test_read_drive_ok(tmp_path):
    _make_drive(tmp_path)
    drive = kr.read_drive(tmp_path, "2011_09_26_drive_0001_sync")
    assert drive.frames == (0, 1, 2) and drive.date == "2011_09_26"
    assert kr.read_image(drive.left_paths[2]).shape == (4, 6, 3)
    assert [n for _, n, _ in kr.find_drives(tmp_path)] == ["2011_09_26_drive_0001_sync"]


def test_read_drive_errors(tmp_path):
    _make_drive(tmp_path / "a", skip=1)
    with pytest.raises(ValueError, match=r"image_02/data: frames not contiguous, missing \[1\]"):
        kr.read_drive(tmp_path / "a", "2011_09_26_drive_0001_sync")
    _make_drive(tmp_path / "b", n=3, right_n=2)
    with pytest.raises(ValueError, match="image_03 has 2"):
        kr.read_drive(tmp_path / "b", "2011_09_26_drive_0001_sync")
    with pytest.raises(ValueError, match="not a KITTI raw drive name"):
        kr.drive_date("drive_1")


def test_decode_image_errors():
    with pytest.raises(ValueError, match="frame.png: cannot decode"):
        kr.decode_image(b"\x89PNG\r\n\x1a\nxxxx", "frame.png")
    with pytest.raises(ValueError, match="empty"):
        kr.decode_image(b"", "e.png")
