"""Shard sets on disk: a writer of one kind never replaces a set of another kind (raw clips vs KITTI
2015), and an index.json with a wrong-typed field is an error naming the file and the field."""

from __future__ import annotations

import json
import re

import pytest
from test_shard_fixtures import make_kitti2015_tree, make_train_shards, run_command

from mmsf.commands import shard as shard_command
from mmsf.commands import shard_kitti2015 as shard_kitti2015_command
from mmsf.data.shards import index as shard_index
from mmsf.data.shards.reader import recorded_entry

INDEX_NAME = shard_index.INDEX_NAME

DRIVE = "2011_09_26_drive_0001_sync"


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_shard_kitti2015_refuses_to_replace_a_raw_clip_set_and_back(tmp_path):
    raw = make_train_shards(tmp_path / "r", train={DRIVE: 6}, val={"2011_09_26_drive_0002_sync": 5},
                            num_shards=1)
    before = _snapshot(raw)
    kitti = make_kitti2015_tree(tmp_path / "kitti", [0])
    argv = ["--root", str(kitti), "--num-scenes", "1", "--shards", "1", "--no-progress"]
    with pytest.raises(FileExistsError, match=re.escape(f"{raw}/{INDEX_NAME}: {raw} holds a shard set of "
                                                        "kind 'kitti_raw'; refusing to replace it with one "
                                                        "of kind 'kitti2015'")):
        run_command(shard_kitti2015_command, [*argv, "--out", str(raw)])
    assert _snapshot(raw) == before
    k15 = tmp_path / "k15"
    assert run_command(shard_kitti2015_command, [*argv, "--out", str(k15)]) == 0
    assert run_command(shard_kitti2015_command, [*argv, "--out", str(k15)]) == 0  # its own kind: replaced
    k15_before = _snapshot(k15)
    r = tmp_path / "r"
    with pytest.raises(FileExistsError, match="holds a shard set of kind 'kitti2015'; refusing to replace "
                                              "it with one of kind 'kitti_raw'"):
        run_command(shard_command, ["--split", str(r / "split.json"), "--subset", "train", "--root",
                                    str(r / "raw"), "--out", str(k15), "--shards", "1", "--no-progress"])
    assert _snapshot(k15) == k15_before


@pytest.fixture()
def small_set(tmp_path):
    keys = ["s0", "s1", "s2"]
    out = tmp_path / "S"
    def make(i: int) -> dict:
        return {"__key__": keys[i], "a.json": shard_index.json_bytes(i)}

    shard_index.write_shard_set(out_dir=out, keys=keys, make_sample=make, num_shards=2, seed=0,
                                extra={"kind": "test"}, progress=False)
    return out


@pytest.mark.parametrize("edit,field,problem", [
    (lambda ix: ix["shards"][0].update(bytes="1024"), "shards[0].bytes", "must be an integer, got a string"),
    (lambda ix: ix["shards"][1].update(name=7), "shards[1].name", "must be a string, got an integer"),
    (lambda ix: ix["shards"][0].update(name="../escape.tar"), "shards[0].name", "must be shard-NNNNNN.tar"),
    (lambda ix: ix["shards"][0].update(samples="s0"), "shards[0].samples", "must be a list"),
    (lambda ix: ix["shards"][0]["member_crc32"].update({"s0.a.json": None}),
     "shards[0].member_crc32['s0.a.json']", "must be an integer, got null"),
    (lambda ix: ix.update(num_samples=True), "num_samples", "must be an integer, got a boolean"),
    (lambda ix: ix.update(shards={}), "shards", "must be a list, got an object"),
    (lambda ix: ix.update(num_samples=4), "num_samples", "is 4, the shards list 3"),
])
def test_a_wrong_typed_index_field_is_named(small_set, edit, field, problem):
    path = small_set / INDEX_NAME
    index = json.loads(path.read_text())
    edit(index)
    path.write_text(json.dumps(index))
    message = re.escape(f"{path}: field {field} ") + ".*" + re.escape(problem)
    for read in (shard_index.read_index, shard_index.shard_urls, shard_index.verify_shards):
        with pytest.raises(ValueError, match=message):
            read(small_set)
    with pytest.raises(ValueError, match=message):  # the lazy reader of the loader, too
        recorded_entry(str(small_set / "shard-000000.tar"))
