"""WSVD curation filters on synthetic stereo videos: every injected defect is dropped by exactly the
filter that targets it, clean videos pass, black borders are cropped and K follows the crop."""

from __future__ import annotations

import dataclasses
import json
import tarfile

import cv2
import numpy as np
import pytest
from wsvd_fixtures import TEST_CONFIG, by_video, curated, synthetic_set

from mmsf.data.wsvd import filters as wsvd_filters
from mmsf.synth.stereo_video import EXPECTED_FILTER


@pytest.mark.parametrize("source", ["videos", "frames"])
def test_each_defect_is_dropped_by_exactly_its_filter(tmp_path_factory, source):
    _, expected = synthetic_set(tmp_path_factory)
    _, report = curated(tmp_path_factory, source=source)
    clips = by_video(report)
    assert set(clips) == set(expected["videos"])
    for video_id, info in expected["videos"].items():
        clip = clips[video_id]
        if info["filter"] is None:
            assert clip["status"] == "kept", (video_id, clip["reason"], clip["measurements"])
            assert clip["dropped_by"] is None and clip["samples"] == 1 and clip["windows"] == 2
        else:
            assert clip["status"] == "dropped" and clip["dropped_by"] == info["filter"], (video_id, clip)
            assert clip["reason"].startswith(info["filter"] + ":")
            m = clip["measurements"][info["filter"]]
            # the measured value is on the wrong side of its threshold, and the report says which side
            assert (m["value"] < m["threshold"]) if m["rule"] == ">=" else (m["value"] > m["threshold"]), m
    assert report["kept_clips"] == sum(1 for v in expected["videos"].values() if v["filter"] is None)
    dropped = {f: sum(1 for v in expected["videos"].values() if v["filter"] == f)
               for f in EXPECTED_FILTER.values() if f}
    assert report["dropped_by"] == dropped


def test_black_borders_are_cropped_and_the_principal_point_follows(tmp_path_factory):
    _, expected = synthetic_set(tmp_path_factory)
    shards, report = curated(tmp_path_factory)
    bars = expected["letterbox_bars"]  # top 8, bottom 4, left 6, right 2 of a 96x64 view
    width = expected["width"] - bars["left"] - bars["right"]
    height = expected["height"] - bars["top"] - bars["bottom"]
    assert by_video(report)["letterbox"]["crop"] == [bars["left"], bars["top"], width, height]
    assert by_video(report)["clean_0"]["crop"] == [0, 0, expected["width"], expected["height"]]
    samples = {}
    for tar in sorted(shards.glob("*.tar")):
        with tarfile.open(tar) as tf:
            for member in tf.getmembers():
                key, _, field = member.name.partition(".")
                samples.setdefault(key, {})[field] = tf.extractfile(member).read()
    letterbox = next(s for k, s in samples.items() if k.startswith("letterbox_c0000-"))
    calib = json.loads(letterbox["calib.json"])
    k = np.array(calib["k_left"])
    assert calib["image_size"] == [width, height]
    # f = 700 px at the centre of the cropped picture (the bars are padding): the uncropped frame's
    # centre would sit at (48 - 6, 32 - 8) = (42, 24) after the crop; it moves to (44, 26).
    assert k[0, 0] == k[1, 1] == 700.0 and (k[0, 2], k[1, 2]) == (width / 2, height / 2)
    assert (k[0, 2], k[1, 2]) != (expected["width"] / 2 - bars["left"], expected["height"] / 2 - bars["top"])
    image = cv2.imdecode(np.frombuffer(letterbox["l0.jpg"], np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (height, width, 3)
    assert np.percentile(image[:2], 98) > TEST_CONFIG.black_level  # no bar left in the stored frame
    meta = json.loads(letterbox["meta.json"])
    assert meta["crop"] == [bars["left"], bars["top"], width, height]
    assert meta["assumed_intrinsics"] and meta["assumed_baseline"] and meta["source"] == "wsvd"


def test_swap_action_keeps_the_swapped_video_with_views_exchanged(tmp_path_factory):
    data, _ = synthetic_set(tmp_path_factory)
    clips = tmp_path_factory.mktemp("swap") / "clips.json"
    clips.write_text(json.dumps([{"video_id": "swapped", "clips": [{"frames": list(range(28))}]}]))
    cfg = dataclasses.replace(TEST_CONFIG, swapped_action="swap")
    shards, report = curated(tmp_path_factory, name="swap", cfg=cfg, clips=clips)
    clip = by_video(report)["swapped"]
    assert clip["status"] == "kept" and clip["views_swapped"] and "views swapped" in clip["reason"]
    assert clip["measurements"]["swapped"]["value"] < 0
    with tarfile.open(next(shards.glob("*.tar"))) as tf:
        left = tf.extractfile(next(m for m in tf.getmembers() if m.name.endswith(".l0.jpg"))).read()
    stored = cv2.imdecode(np.frombuffer(left, np.uint8), cv2.IMREAD_COLOR).astype(np.float32)
    capture = cv2.VideoCapture(str(data / "videos" / "swapped.mp4"))
    _, frame = capture.read()
    capture.release()
    source_left, source_right = frame[:, :96].astype(np.float32), frame[:, 96:].astype(np.float32)
    # the stored left view is the video's right half (up to JPEG noise), not its left half
    assert np.abs(stored - source_right).mean() < 0.3 * np.abs(stored - source_left).mean()


def test_contact_sheet_shows_kept_green_and_dropped_red(tmp_path_factory):
    _, report = curated(tmp_path_factory)
    shards_dir, _ = curated(tmp_path_factory)
    sheet = cv2.imread(str(shards_dir.parent / "report.png"))
    assert sheet is not None and sheet.shape[0] >= 2 * 120  # 11 tiles in rows of 6
    green = np.all(sheet == (60, 180, 60), axis=-1).sum()
    red = np.all(sheet == (40, 40, 210), axis=-1).sum()
    kept, dropped = report["kept_clips"], report["num_clips"] - report["kept_clips"]
    # each tile's frame is a 4-px rectangle of ~180x120: about 2400 pixels of its colour
    assert green > 2000 * kept and red > 2000 * dropped


def test_black_border_box_peels_bars_from_the_boundary_only():
    rng = np.random.default_rng(0)
    view = rng.integers(60, 255, size=(40, 50, 3), dtype=np.uint8)
    view[:5], view[-3:], view[:, :4] = 0, 0, 0
    view[20] = 0  # a dark stripe inside the picture stays
    assert wsvd_filters.black_border_box([view, view], black_level=20, max_fraction=0.4) == (4, 5, 46, 32)


def test_overlay_mask_finds_static_text_on_a_moving_scene():
    rng = np.random.default_rng(1)
    greys = []
    for _ in range(8):
        g = cv2.GaussianBlur(rng.integers(0, 255, size=(64, 96), dtype=np.uint8), (0, 0), 1.5)
        cv2.putText(g, "LOGO", (10, 50), cv2.FONT_HERSHEY_SIMPLEX, 0.6, 255, 2)
        greys.append(g)
    mask = wsvd_filters.overlay_mask(greys, persistence=0.85, max_std=6.0)
    assert mask.mean() > 0.01 and not mask[:30].any()  # all of it on the text, none above it
