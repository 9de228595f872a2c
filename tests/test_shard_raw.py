"""`mmsf shard`: deterministic tars readable by plain webdataset, every window reachable."""

from __future__ import annotations

import collections
import hashlib
import json
import tarfile

import cv2
import numpy as np
import pytest
import webdataset as wds
from test_shard_fixtures import make_raw_tree, run_command, write_scene_list

from mmsf.commands import shard as shard_command
from mmsf.commands import split as split_command
from mmsf.data.shards.index import png_size, read_index, shard_urls, verify_shards
from mmsf.data.shards.raw_clips import clip_runs

A, B, C, D = (f"2011_09_26_drive_000{i}_sync" for i in (1, 2, 3, 4))
FRAMES = {A: 13, B: 5, C: 9}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("shard")
    root = make_raw_tree(tmp / "raw", {**FRAMES, D: 6})
    split = tmp / "split.json"
    run_command(split_command, ["--train", str(write_scene_list(tmp / "t.txt", [A, B, C])),
                                "--val", str(write_scene_list(tmp / "v.txt", [D])), "--root", str(root),
                                "--out", str(split)])
    return tmp, root, split


def shard(data, out, *extra):
    tmp, root, split = data
    args = ["--split", str(split), "--subset", "train", "--root", str(root), "--out", str(out),
            "--shards", "3", "--no-progress", *extra]
    assert run_command(shard_command, args) == 0
    return out


def test_clip_runs_cover_every_window_once_and_frames_at_most_twice():
    for n in range(5, 40):
        runs = clip_runs(n, 5)
        windows = [first + s for first, _, starts in runs for s in starts]
        assert windows == list(range(n - 4)), n
        stored = collections.Counter(f for first, end, _ in runs for f in range(first, end))
        assert max(stored.values()) <= 2 and set(stored) == set(range(n))
        for first, end, starts in runs:  # each owned window lies inside its run
            assert first + starts[-1] + 5 <= end
    assert clip_runs(4, 5) == []
    assert clip_runs(13, 5) == [(0, 8, (0, 1, 2, 3)), (4, 12, (0, 1, 2, 3)), (8, 13, (0,))]


def test_same_inputs_give_byte_identical_tars(data):
    tmp = data[0]
    first = read_index(shard(data, tmp / "s1"))
    second = read_index(shard(data, tmp / "s2"))
    assert [s["sha256"] for s in first["shards"]] == [s["sha256"] for s in second["shards"]]
    for entry in first["shards"]:
        digest = hashlib.sha256((tmp / "s1" / entry["name"]).read_bytes()).hexdigest()
        assert digest == entry["sha256"] and (tmp / "s1" / entry["name"]).stat().st_size == entry["bytes"]
    assert verify_shards(tmp / "s1") == []
    other = read_index(shard(data, tmp / "s3", "--seed", "1"))
    assert [s["samples"] for s in other["shards"]] != [s["samples"] for s in first["shards"]]
    with tarfile.open(tmp / "s1" / "shard-000000.tar") as tar:
        members = tar.getmembers()
    assert {(m.mtime, m.uid, m.gid, m.uname, m.gname) for m in members} == {(946684800, 0, 0, "mmsf", "mmsf")}
    keys = [m.name.split(".", 1)[0] for m in members]
    assert keys == sorted(keys, key=keys.index)  # the members of a sample are contiguous
    for key in set(keys):
        fields = [m.name.split(".", 1)[1] for m in members if m.name.split(".", 1)[0] == key]
        assert fields == sorted(fields)

def test_plain_webdataset_reads_every_window_and_original_bytes(data):
    tmp, root, _ = data
    out = shard(data, tmp / "plain")
    index = json.loads((out / "index.json").read_text())
    assert index["num_samples"] == 3 + 1 + 2 and index["num_windows"] == 9 + 1 + 5
    assert index["num_shards"] == 3 and sorted(len(s["samples"]) for s in index["shards"]) == [2, 2, 2]
    windows, stored = set(), collections.Counter()
    for sample in wds.WebDataset(shard_urls(out), shardshuffle=False, empty_check=False):
        meta = json.loads(sample["meta.json"])
        calib = json.loads(sample["calib.json"])
        drive = meta["drive"]
        assert sample["__key__"] == f"{drive}-{meta['frames'][0]:010d}"
        assert calib["image_size"] == [96, 32] and calib["date"] == "2011_09_26"
        assert abs(calib["baseline"] - 0.54) < 1e-9 and calib["k_left"][0][0] == 70.0
        for t, frame in enumerate(meta["frames"]):
            for view, camera in (("l", 2), ("r", 3)):
                src = root / "2011_09_26" / drive / f"image_0{camera}" / "data" / f"{frame:010d}.png"
                assert sample[f"{view}{t}.png"] == src.read_bytes()  # never re-encoded
            stored[(drive, frame)] += 1
        assert f"l{len(meta['frames'])}.png" not in sample
        windows |= {(drive, meta["frames"][s]) for s in meta["window_starts"]}
        assert all(s + 5 <= len(meta["frames"]) for s in meta["window_starts"])
    assert windows == {(d, s) for d, n in FRAMES.items() for s in range(n - 4)}
    assert max(stored.values()) <= 2
    assert set(stored) == {(d, f) for d, n in FRAMES.items() for f in range(n)}


def test_jpeg_transcode(data):
    tmp, root, _ = data
    out = shard(data, tmp / "jpg", "--image-format", "jpg", "--workers", "1")
    sample = next(iter(wds.WebDataset(shard_urls(out), shardshuffle=False)))
    assert "l0.jpg" in sample and "l0.png" not in sample
    meta = json.loads(sample["meta.json"])
    src = cv2.imread(str(root / "2011_09_26" / meta["drive"] / "image_02" / "data"
                         / f"{meta['frames'][0]:010d}.png"))
    params = [cv2.IMWRITE_JPEG_QUALITY, 92,
              cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420]
    assert sample["l0.jpg"] == cv2.imencode(".jpg", src, params)[1].tobytes()
    img = cv2.imdecode(np.frombuffer(sample["l0.jpg"], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == src.shape
    assert read_index(out)["image_format"] == "jpg"


def test_corrupt_and_missing_frames_are_named(data, tmp_path):
    _, root, split = data
    broken = make_raw_tree(tmp_path / "raw", {**FRAMES, D: 6})
    target = broken / "2011_09_26" / C / "image_03" / "data" / "0000000006.png"
    target.write_bytes(target.read_bytes()[:-30])
    args = ["--split", str(split), "--subset", "train", "--root", str(broken), "--out", str(tmp_path / "o"),
            "--shards", "2", "--no-progress"]
    with pytest.raises(ValueError, match="0000000006.png: truncated PNG"):
        run_command(shard_command, args)
    assert not (tmp_path / "o").exists() and not list(tmp_path.glob(".o.*"))
    data_bytes = bytearray(target.read_bytes())
    with pytest.raises(ValueError, match="CRC mismatch"):
        data_bytes[40] ^= 0xFF
        png_size(bytes(data_bytes) + b"\0" * 30, "x.png")
    target.unlink()
    with pytest.raises(ValueError, match=rf"{C}: image_02 has 9 frames but image_03 has 8"):
        run_command(shard_command, args)


def test_write_tar_is_byte_identical_to_webdataset_tarwriter(tmp_path):
    from webdataset import TarWriter

    from mmsf.data.shards.tar_writer import TAR_MTIME, TAR_USER, write_tar

    rng = np.random.default_rng(0)
    samples = [{"__key__": "a-0000000000", "l0.png": rng.bytes(70_000), "meta.json": b"{}",
                "calib.json": b"text", "__extra__": b"dropped", "x.bin": b""},
               {"__key__": "b" * 120, "l0.png": rng.bytes(511), "r0.png": bytearray(rng.bytes(1537))}]
    size, digest = write_tar(tmp_path / "ours.tar", samples)
    with open(tmp_path / "wds.tar", "wb") as fh:
        writer = TarWriter(fh, user=TAR_USER, group=TAR_USER, encoder=False, mtime=TAR_MTIME, compress=False)
        for sample in samples:
            writer.write({k: v for k, v in sample.items() if k != "__extra__"})
        writer.close()
    ours = (tmp_path / "ours.tar").read_bytes()
    assert ours == (tmp_path / "wds.tar").read_bytes()
    assert size == len(ours) and digest == hashlib.sha256(ours).hexdigest()
    read = list(wds.WebDataset(str(tmp_path / "ours.tar"), shardshuffle=False, empty_check=False))
    assert read[1]["__key__"] == "b" * 120 and read[1]["r0.png"] == bytes(samples[1]["r0.png"])
    with pytest.raises(ValueError, match="doesn't map to bytes"):
        write_tar(tmp_path / "bad.tar", [{"__key__": "k", "x.png": "text"}])


def test_prefetch_keeps_order_and_reraises():
    from mmsf.data.shards.tar_writer import prefetch

    assert list(prefetch(iter(range(50)))) == list(range(50))

    def failing():
        yield 1
        raise ValueError("frame 7: truncated")

    with pytest.raises(ValueError, match="frame 7"):
        list(prefetch(failing()))
    early = prefetch(iter(range(100)), depth=1)
    assert next(early) == 0
    early.close()  # a consumer that stops early does not leave the producer thread blocked


def expected_samples(root):
    """Each sample of a raw shard set rebuilt from the source tree alone (not through the writer)."""
    from mmsf.data.formats.kitti_raw import parse_calib_cam_to_cam
    from mmsf.data.shards.index import calib_record, json_bytes

    samples = {}
    for drive, num_frames in FRAMES.items():
        calib = parse_calib_cam_to_cam(root / "2011_09_26" / "calib_cam_to_cam.txt")
        for first, end, starts in clip_runs(num_frames, 5):
            key = f"{drive}-{first:010d}"
            sample = {"__key__": key, "calib.json": json_bytes(calib_record(calib, "2011_09_26"))}
            for t, frame in enumerate(range(first, end)):
                for view, camera in (("l", 2), ("r", 3)):
                    path = root / "2011_09_26" / drive / f"image_0{camera}" / "data" / f"{frame:010d}.png"
                    sample[f"{view}{t}.png"] = path.read_bytes()
            sample["meta.json"] = json_bytes({
                "drive": drive, "date": "2011_09_26", "frames": list(range(first, end)),
                "window_starts": list(starts), "clip_length": 5, "source": "kitti_raw"})
            samples[key] = sample
    return samples


def test_every_tar_equals_webdataset_tarwriter_output_and_parallelism_changes_no_byte(data, monkeypatch):
    from webdataset import TarWriter

    import mmsf.data.shards.tar_writer as tar_writer
    from mmsf.data.shards.tar_writer import TAR_MTIME, TAR_USER

    tmp, root, _ = data
    out = shard(data, tmp / "ref")
    index = read_index(out)
    expected = expected_samples(root)
    for entry in index["shards"]:
        with open(tmp / "ref.tar", "wb") as fh:
            writer = TarWriter(fh, user=TAR_USER, group=TAR_USER, encoder=False, mtime=TAR_MTIME,
                               compress=False)
            for key in entry["samples"]:
                writer.write(expected[key])
            writer.close()
        reference = (tmp / "ref.tar").read_bytes()
        assert (out / entry["name"]).read_bytes() == reference, entry["name"]
        assert entry["sha256"] == hashlib.sha256(reference).hexdigest() and entry["bytes"] == len(reference)
    for parallel in (1, 3):  # one shard at a time, or every shard at once: the same bytes
        monkeypatch.setattr(tar_writer, "PARALLEL_SHARDS", parallel)
        other = shard(data, tmp / f"parallel{parallel}")
        assert (other / "index.json").read_bytes() == (out / "index.json").read_bytes()
        for entry in index["shards"]:
            assert (other / entry["name"]).read_bytes() == (out / entry["name"]).read_bytes()


def test_mapped_frames_and_an_empty_frame(data, tmp_path):
    from mmsf.data.shards.raw_clips import FrameSource
    from mmsf.data.shards.tar_writer import map_frame

    _, root, split = data
    path = root / "2011_09_26" / A / "image_02" / "data" / "0000000003.png"
    assert bytes(map_frame(path)) == path.read_bytes()
    with pytest.raises(FileNotFoundError, match="nope.png: frame not found"):
        map_frame(tmp_path / "nope.png")
    (tmp_path / "empty.png").write_bytes(b"")
    assert map_frame(tmp_path / "empty.png") == b""
    with pytest.raises(ValueError, match="empty.png: empty image file"):
        FrameSource(image_format="png", verify="crc").read(tmp_path / "empty.png", (96, 32))
    broken = make_raw_tree(tmp_path / "raw", {**FRAMES, D: 6})
    (broken / "2011_09_26" / B / "image_02" / "data" / "0000000002.png").write_bytes(b"")
    args = ["--split", str(split), "--subset", "train", "--root", str(broken), "--out", str(tmp_path / "o"),
            "--shards", "3", "--no-progress"]
    with pytest.raises(ValueError, match=f"{B}/image_02/data/0000000002.png: empty image file"):
        run_command(shard_command, args)
    assert not (tmp_path / "o").exists() and not list(tmp_path.glob(".o.*"))


def test_fast_member_header_equals_tarfile_header():
    import random
    import string

    from mmsf.data.shards.tar_writer import _tarfile_member_header, tar_member_header

    rng = random.Random(0)
    cases = [(name, size) for name in ("x", "a" * 100, "a" * 101, "é.png", "k-0000000000.l0.png", "a/b c.png")
             for size in (0, 1, 511, 512, 1 << 20, 8**11 - 1, 8**11)]
    alphabet = string.ascii_letters + string.digits + "._-/ "
    for _ in range(500):  # names around the 100-byte USTAR limit, sizes around the 8 GiB one
        name = "".join(rng.choice(alphabet) for _ in range(rng.randint(1, 110)))
        cases.append((name, rng.choice([rng.randint(0, 1 << 24), rng.randint(8**11 - 3, 8**11 + 3)])))
    for name, size in cases:
        assert tar_member_header(name, size) == _tarfile_member_header(name, size), (name, size)


def test_a_failing_shard_stops_the_others_and_its_own_error_surfaces(tmp_path, monkeypatch):
    import threading
    import types

    import mmsf.data.shards.index as shards
    import mmsf.data.shards.tar_writer as tar_writer

    # The writer's stop flag is the first Event tar_writer makes in write_shard_set; recording it lets the
    # samples wait for it instead of sleeping, so the order of events does not depend on the load.
    events = []

    class RecordedEvent(threading.Event):
        def __init__(self):
            super().__init__()
            events.append(self)

    monkeypatch.setattr(tar_writer, "threading", types.SimpleNamespace(
        Event=RecordedEvent, Lock=threading.Lock, Thread=threading.Thread))
    monkeypatch.setattr(tar_writer, "PARALLEL_SHARDS", 2)
    keys = [f"k-{i:03d}" for i in range(40)]
    order = shards.assign_shards(len(keys), 4, 0)
    bad = order[1][2]  # the third sample of shard 1, written while shard 0 is in flight
    calls, lock = [], threading.Lock()
    # Shard 1 fails only once shard 0 has asked for its second sample: without this, under load shard 1
    # can reach its error before shard 0's thread has started, and shard 0 is (rightly) cancelled before
    # its first sample, which is a different order of events from the one this test checks.
    shard0_in_flight = threading.Event()

    def make_sample(i):
        with lock:
            calls.append(i)
        if i == order[0][1]:
            shard0_in_flight.set()
        if i == bad:
            assert shard0_in_flight.wait(timeout=300), "shard 0 never asked for its second sample"
            raise ValueError(f"frame {i}.png: corrupted PNG")
        if i not in order[1] and i != order[0][0]:
            # shard 0 from its second sample on (and any other tar) is held until the writer stops
            assert events[0].wait(timeout=300), "the writer never raised its stop flag"
        return {"__key__": keys[i], "x.bin": bytes(100)}

    with pytest.raises(ValueError, match=f"frame {bad}.png: corrupted PNG"):
        shards.write_shard_set(out_dir=tmp_path / "set", keys=keys, make_sample=make_sample, num_shards=4,
                               seed=0, extra={}, progress=False)
    assert not (tmp_path / "set").exists() and list(tmp_path.iterdir()) == []
    called = set(calls)
    assert called & set(order[1]) == set(order[1][:3])  # shard 1 up to its failure
    assert called & set(order[0]) == set(order[0][:2])  # shard 0 stopped at its first sample after it
    # the freed worker may pick up shard 2 before the flag is up: it then asks for one sample at most
    assert called & set(order[2]) <= {order[2][0]} and not called & set(order[3])


def _undecodable_png(data: bytes) -> bytes:
    """The PNG with two bytes of its compressed image data inverted and every chunk CRC recomputed: the
    structure and CRC check passes it, only a decode finds the damage."""
    import struct
    import zlib

    out, pos = bytearray(data[:8]), 8
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], bytearray(data[pos + 8 : pos + 8 + length])
        if kind == b"IDAT":
            body[length // 2] ^= 0xFF
            body[length // 2 + 1] ^= 0xFF
        out += struct.pack(">I", length) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        pos += 12 + length
    return bytes(out)


def test_verify_decode_finds_damage_the_crc_check_cannot(data, tmp_path):
    _, _, split = data
    root = make_raw_tree(tmp_path / "raw", {**FRAMES, D: 6})
    target = root / "2011_09_26" / B / "image_02" / "data" / "0000000003.png"
    target.write_bytes(_undecodable_png(target.read_bytes()))
    args = ["--split", str(split), "--subset", "train", "--root", str(root), "--shards", "2", "--no-progress"]
    assert run_command(shard_command, [*args, "--out", str(tmp_path / "crc")]) == 0  # stored as it is
    with pytest.raises(ValueError, match=rf"{B}/image_02/data/0000000003.png: cannot decode"):
        run_command(shard_command, [*args, "--out", str(tmp_path / "decode"), "--verify", "decode"])
    assert not (tmp_path / "decode").exists()


def test_clip_length_sets_the_stored_runs_and_windows(data):
    tmp = data[0]
    out = shard(data, tmp / "l3", "--clip-length", "3")
    index = read_index(out)
    # every 3-frame window of the 13-, 5- and 9-frame drives: 11 + 3 + 7
    assert index["num_windows"] == 21
    windows = set()
    for sample in wds.WebDataset(shard_urls(out), shardshuffle=False):
        meta = json.loads(sample["meta.json"])
        stored = sorted(k for k in sample if k.startswith("l") and k.endswith(".png"))
        assert len(stored) == len(meta["frames"]) <= 4  # runs of 2 (L - 1) frames
        assert meta["frames"] == list(range(meta["frames"][0], meta["frames"][0] + len(stored)))
        for start in meta["window_starts"]:
            assert start + 3 <= len(stored)
            windows.add((meta["drive"], meta["frames"][start]))
    assert windows == {(d, f) for d, n in FRAMES.items() for f in range(n - 2)}


def test_fewer_than_one_shard_is_refused(data, tmp_path):
    _, root, split = data
    with pytest.raises(ValueError, match="--shards must be >= 1, got 0"):
        run_command(shard_command, ["--split", str(split), "--subset", "train", "--root", str(root),
                                    "--out", str(tmp_path / "o"), "--shards", "0", "--no-progress"])
    assert not (tmp_path / "o").exists()
