"""WSVD curation inputs and sampling: every 4th frame / every 2nd sequence, stored runs, clip lists
(JSON manifest, released pickles through a restricted unpickler), strict config, clear errors."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from wsvd_fixtures import by_video, curated, synthetic_set

from mmsf.config import ConfigError, load_config
from mmsf.data.wsvd.curate import group_runs, sample_positions, sequence_starts
from mmsf.data.wsvd.filters import CurationConfig
from mmsf.data.wsvd.sources import VideoSource, find_sources, read_clip_list


def test_every_4th_frame_and_every_2nd_sequence():
    frames = list(range(100, 148))  # a clip of 48 listed frames
    sampled = [frames[p] for p in sample_positions(len(frames), frame_sampling=4)]
    assert sampled == list(range(100, 148, 4))  # 12 frames
    starts = sequence_starts(len(sampled), clip_length=5, sequence_sampling=2)
    assert starts == [0, 2, 4, 6]  # of the 8 overlapping 5-frame sequences, every 2nd
    runs = group_runs(starts, clip_length=5, sequence_sampling=2)
    assert runs == [(0, 7, [0, 2]), (4, 11, [0, 2])]
    # every kept sequence is owned by exactly one run, and no frame is stored more than twice
    owned = [first + w for first, _, ws in runs for w in ws]
    assert owned == starts
    stored = np.zeros(len(sampled), int)
    for first, end, _ in runs:
        stored[first:end] += 1
    assert stored.max() <= 2
    assert sequence_starts(4, clip_length=5, sequence_sampling=2) == []  # < 5 sampled frames: no clip


def test_stored_frames_are_every_4th_of_the_clip(tmp_path_factory):
    _, report = curated(tmp_path_factory)
    clip = by_video(report)["clean_0"]
    assert clip["listed_frames"] == 28 and clip["sampled_frames"] == 7
    assert clip["samples"] == 1 and clip["windows"] == 2


def test_json_manifest_clips_short_ones_dropped_and_gaps_kept(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("manifest")
    gaps = [0, 1, 2, 3, 5, 6, 7, 8, 10, 12, 13, 14, 16, 17, 18, 20, 21, 22, 23, 25, 26, 27]
    manifest = tmp / "clips.json"
    manifest.write_text(json.dumps([{"video_id": "clean_1", "clips": [
        {"frames": list(range(0, 16)), "label": 1},  # 4 sampled frames: too short
        {"frames": gaps, "label": -1}]}]))
    shards, report = curated(tmp_path_factory, name="manifest", clips=manifest)
    assert report["num_clips"] == 2 and report["num_videos"] == 1
    short, gappy = report["clips"]
    assert short["dropped_by"] == "too_short" and short["measurements"]["too_short"]["value"] == 4
    assert gappy["status"] == "kept" and gappy["label"] == -1 and gappy["sampled_frames"] == 6
    index = json.loads((shards / "index.json").read_text())
    keys = [k for entry in index["shards"] for k in entry["samples"]]
    assert keys == ["clean_1_c0001-0000000000"]  # <video>_c<clip>-<first stored frame>
    import webdataset as wds

    (sample,) = list(wds.WebDataset([str(p) for p in sorted(shards.glob("*.tar"))], shardshuffle=False))
    # every 4th *listed* frame (the released loader subsamples the list, gaps and all)
    assert json.loads(sample["meta.json"])["frames"] == gaps[::4][:5] and len(gaps[::4]) == 6


def _wsvd_pickle(path, protocol):
    videos = [{"name": "abcdefghijk.f264", "clips": [
                  {"frames": np.arange(10, 30, dtype=np.int32), "label": 1},
                  {"frames": np.array([3, 5, 9], np.int32), "label": -1}]},
              {"name": "ZYX-_w12345", "clips": [{"frames": np.arange(4, dtype=np.int32), "label": 1}]}]
    path.write_bytes(pickle.dumps(videos, protocol=protocol))


@pytest.mark.parametrize("protocol", [2, pickle.HIGHEST_PROTOCOL])
def test_restricted_unpickler_reads_a_wsvd_clip_pickle(tmp_path, protocol):
    path = tmp_path / "wsvd_test_clip_frame_ids.pkl"
    _wsvd_pickle(path, protocol)
    clips = read_clip_list(path)
    assert list(clips) == ["abcdefghijk", "ZYX-_w12345"]  # the format suffix is stripped
    first, second = clips["abcdefghijk"]
    assert first.frames == tuple(range(10, 30)) and first.label == 1 and first.index == 0
    assert second.frames == (3, 5, 9) and second.label == -1 and second.index == 1


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_restricted_unpickler_refuses_a_malicious_global(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps([{"name": "x", "clips": [_Exploit(marker)]}]))
    with pytest.raises(ValueError, match=r"evil\.pkl.*(posix|os)\.system is not allowed"):
        read_clip_list(path)
    assert not marker.exists()


def test_bad_manifest_names_file_and_place(tmp_path):
    path = tmp_path / "clips.json"
    path.write_text(json.dumps([{"video_id": "a", "clips": [{"frames": [1, -2]}]}]))
    with pytest.raises(ValueError, match=r"clips\.json: clip manifest invalid at 0/clips/0/frames/1"):
        read_clip_list(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match=r"clips\.json: invalid JSON"):
        read_clip_list(path)


def test_config_is_strict_and_names_the_key(tmp_path):
    path = tmp_path / "curation.yaml"
    path.write_text("min_width: 64\nmax_vertical_disparty: 2\n")
    with pytest.raises(ConfigError, match=r"curation\.yaml.*max_vertical_disparty"):
        load_config(path, CurationConfig)
    path.write_text("min_width: 64\nswapped_action: flip\n")
    with pytest.raises(ConfigError, match="swapped_action"):
        load_config(path, CurationConfig)
    path.write_text("min_width: 64\nmax_vertical_disparity: 2\n")
    assert load_config(path, CurationConfig).max_vertical_disparity == 2.0


def test_unreadable_video_and_frames_name_the_file(tmp_path_factory, tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00\x01not a video" * 10)
    with pytest.raises(ValueError, match=r"broken\.mp4: cannot open video"):
        VideoSource("broken", bad).frame_indices()
    data, _ = synthetic_set(tmp_path_factory)
    folder = tmp_path / "data" / "v1"
    folder.mkdir(parents=True)
    for view in ("l", "r"):
        good = data / "frames" / "data" / "clean_0" / f"000000_{view}.jpg"
        (folder / f"000000_{view}.jpg").write_bytes(good.read_bytes())
    (folder / "000001_l.jpg").write_bytes(b"garbage")
    (folder / "000001_r.jpg").write_bytes(b"garbage")
    (source,) = find_sources(frames=tmp_path)
    with pytest.raises(ValueError, match=r"v1/000001_l\.jpg: cannot decode image"):
        list(source.read([0, 1]))
    (folder / "000002_l.jpg").write_bytes(b"x")
    with pytest.raises(ValueError, match=r"v1: left/right frames differ"):
        source.frame_indices()
