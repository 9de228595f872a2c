"""`mmsf split`: scene lists + tree -> split manifest, with the errors a user hits."""

from __future__ import annotations

import json

import pytest
from test_shard_fixtures import make_raw_tree, run_command, write_scene_list

from mmsf.commands import split as split_command
from mmsf.data.formats.splits import make_split, read_scene_list, read_split

A, B, C, X = (f"2011_09_26_drive_000{i}_sync" for i in (1, 2, 3, 9))


@pytest.fixture()
def tree(tmp_path):
    return make_raw_tree(tmp_path / "raw", {A: 6, B: 5, C: 9})


def test_split_command_writes_manifest(tree, tmp_path):
    train = write_scene_list(tmp_path / "train.txt", [C, A])
    val = write_scene_list(tmp_path / "val.txt", [B])
    excl = write_scene_list(tmp_path / "excl.txt", [X])  # excluded drives need not exist
    out = tmp_path / "out" / "split.json"
    args = ["--train", str(train), "--val", str(val), "--exclude", str(excl), "--root", str(tree),
            "--out", str(out)]
    assert run_command(split_command, args) == 0
    data = json.loads(out.read_text())
    assert data == {"train": [C, A], "val": [B], "excluded": [X], "frames": {C: 9, A: 6, B: 5},
                    "root": str(tree)}
    split = read_split(out)
    assert split.drives("train") == (C, A) and split.frames[B] == 5


def test_drive_in_two_lists_is_named(tree):
    with pytest.raises(ValueError, match=f"{A} is in both the train and the excluded list"):
        make_split(train=[A], val=[B], excluded=[A], root=tree)
    with pytest.raises(ValueError, match=f"{B} is in both the train and the val list"):
        make_split(train=[B], val=[B], excluded=[], root=tree)


def test_missing_drive_is_named(tree):
    with pytest.raises(FileNotFoundError, match=f"val drive {X} is missing under"):
        make_split(train=[A], val=[X], excluded=[], root=tree)


def test_scene_list_errors_name_file_and_line(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{A}\n\nnot_a_drive\n")
    with pytest.raises(ValueError, match=r"bad.txt:3: 'not_a_drive'"):
        read_scene_list(bad)
    dup = tmp_path / "dup.txt"
    dup.write_text(f"{A}\n{B}\n{A}\n")
    with pytest.raises(ValueError, match=r"dup.txt:3: drive .* listed twice \(first on line 1\)"):
        read_scene_list(dup)
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        read_scene_list(tmp_path / "missing.txt")


def test_read_split_rejects_incomplete_manifest(tmp_path):
    path = tmp_path / "split.json"
    path.write_text(json.dumps({"train": [A], "val": [], "excluded": [], "root": "x"}))
    with pytest.raises(ValueError, match="lacks the key 'frames'"):
        read_split(path)
    path.write_text(json.dumps({"train": [A], "val": [], "excluded": [], "frames": {}, "root": "x"}))
    with pytest.raises(ValueError, match="no frame count"):
        read_split(path)
