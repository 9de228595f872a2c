"""Frame sources, sliding windows and intrinsics of ``mmsf infer`` (no model involved)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mmsf.data.formats.kitti_raw import write_calib_cam_to_cam
from mmsf.evaluation.evaluator import kitti_id
from mmsf.evaluation.loading import network_hw
from mmsf.inference import sources


def write_frames(folder, count, hw=(16, 24)):
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(count):
        img = np.full((*hw, 3), i * 10, np.uint8)
        assert cv2.imwrite(str(folder / f"img_{i:03d}.png"), img)


def test_folder_and_glob_windows_are_named_after_frame_index_3(tmp_path):
    write_frames(tmp_path / "seq", 7)
    (tmp_path / "seq" / "notes.txt").write_text("not an image")
    for source in (str(tmp_path / "seq"), str(tmp_path / "seq" / "img_*.png")):
        opened = sources.open_source(source)
        frames, total = opened.frames, opened.total
        assert total == 7
        got = [
            (index, [name for name, _ in window])
            for index, window in sources.windows(frames, source=source)
        ]
        assert [index for index, _ in got] == [3, 4, 5]
        assert got[0][1] == [f"img_{i:03d}.png" for i in range(5)]
        assert got[-1][1][sources.CENTRE] == "img_005.png"


def test_video_source(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (24, 16))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG .avi files")
    for i in range(6):
        writer.write(np.full((16, 24, 3), i * 30, np.uint8))
    writer.release()
    opened = sources.open_source(str(path))
    assert opened.is_video and opened.fps == pytest.approx(10)
    windows = list(sources.windows(opened.frames, source=str(path)))
    assert [index for index, _ in windows] == [3, 4]
    assert windows[0][1][0][1].shape == (16, 24, 3)


def test_too_few_frames_and_missing_sources_name_the_path(tmp_path):
    write_frames(tmp_path / "short", 4)
    with pytest.raises(ValueError, match=r"short: found 4 frame\(s\), need at least 5"):
        sources.open_source(str(tmp_path / "short"))
    with pytest.raises(FileNotFoundError, match="nowhere"):
        sources.open_source(str(tmp_path / "nowhere"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty: no image files"):
        sources.open_source(str(tmp_path / "empty"))


def test_mixed_frame_sizes_are_an_error(tmp_path):
    write_frames(tmp_path / "mixed", 5)
    cv2.imwrite(str(tmp_path / "mixed" / "img_002.png"), np.zeros((8, 8, 3), np.uint8))
    opened = sources.open_source(str(tmp_path / "mixed"))
    with pytest.raises(ValueError, match="mixed: frame img_002.png has size"):
        list(sources.windows(opened.frames, source="mixed"))


def test_intrinsics_from_flags_calib_and_default(tmp_path):
    k = sources.resolve_intrinsics(intrinsics="700,710,600,180", calib=None, image_hw=(375, 1242))
    assert k.tolist() == [[700, 0, 600], [0, 710, 180], [0, 0, 1]]
    calib = tmp_path / "calib_cam_to_cam.txt"
    k_cal = np.array([[720.0, 0, 620.0], [0, 720.0, 185.0], [0, 0, 1]])
    write_calib_cam_to_cam(calib, k=k_cal, baseline=0.54, image_size=(1240, 376))
    np.testing.assert_allclose(
        sources.resolve_intrinsics(intrinsics=None, calib=str(calib), image_hw=(376, 1240)), k_cal
    )
    half = sources.resolve_intrinsics(intrinsics=None, calib=str(calib), image_hw=(188, 620))  # half size
    assert half[0, 0] == pytest.approx(360.0) and half[0, 2] == pytest.approx(310.0)
    default = sources.resolve_intrinsics(intrinsics=None, calib=None, image_hw=(100, 300))
    assert (
        default[0, 2] == 150 and default[1, 2] == 50 and default[0, 0] == pytest.approx(300 * 721.5377 / 1242)
    )
    with pytest.raises(ValueError, match="fx,fy,cx,cy"):
        sources.resolve_intrinsics(intrinsics="1,2,3", calib=None, image_hw=(10, 10))
    with pytest.raises(ValueError, match="not both"):
        sources.resolve_intrinsics(intrinsics="1,2,3,4", calib=str(calib), image_hw=(10, 10))


def test_kitti_keys_and_resolution_lookup():
    assert kitti_id("kitti2015-000123") == 123
    with pytest.raises(ValueError, match="2011_09_26_drive_0001_sync-0000000000"):
        kitti_id("2011_09_26_drive_0001_sync-0000000000")
    assert network_hw(
        {"config": {"val_data": {"height": 64, "width": 192}}}, height=None, width=None, checkpoint="c"
    ) == (64, 192)
    assert network_hw({}, height=32, width=96, checkpoint="c") == (32, 96)
    with pytest.raises(ValueError, match="c: no stored config.*--height"):
        network_hw({}, height=None, width=None, checkpoint="c")
