"""The committed manifests: schema-valid and mutually consistent (25/7/29 scene split, 61 drives)."""

from __future__ import annotations

import csv
from pathlib import Path

import jsonschema
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
MANIFESTS = REPO / "data_manifests"
SCHEMAS = REPO / "workflow" / "schemas"


def _schema(name: str) -> dict:
    return yaml.safe_load((SCHEMAS / name).read_text(encoding="utf-8"))


def _lines(name: str) -> list[str]:
    text = (MANIFESTS / name).read_text(encoding="utf-8")
    assert text.endswith("\n"), f"{name}: last line must end with a newline"
    return text[:-1].split("\n")


def _tsv(name: str) -> list[dict]:
    with open(MANIFESTS / name, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh, delimiter="\t")
        assert reader.fieldnames == ["name", "url", "size", "sha256"], f"{name}: header {reader.fieldnames}"
        return list(reader)


@pytest.mark.parametrize("name", ["kitti_raw_archives.tsv", "kitti2015_archives.tsv"])
def test_archive_lists_match_schema(name):
    rows = _tsv(name)
    jsonschema.validate(rows, _schema("manifest_archives.schema.yaml"))
    names = [r["name"] for r in rows]
    assert len(names) == len(set(names)), f"{name}: duplicate archive names"
    for row in rows:
        assert row["url"].endswith("/" + row["name"]), row


@pytest.mark.parametrize(
    ("name", "count"),
    [("kitti_train_scenes.txt", 25), ("kitti_val_scenes.txt", 7), ("kitti_excluded_scenes.txt", 29)],
)
def test_scene_lists_match_schema(name, count):
    scenes = _lines(name)
    jsonschema.validate(scenes, _schema("manifest_scene_list.schema.yaml"))
    assert len(scenes) == count


def test_scene_lists_partition_the_61_archived_drives():
    train = set(_lines("kitti_train_scenes.txt"))
    val = set(_lines("kitti_val_scenes.txt"))
    excluded = set(_lines("kitti_excluded_scenes.txt"))
    assert not (train & val) and not (train & excluded) and not (val & excluded)
    rows = _tsv("kitti_raw_archives.tsv")
    drives = {r["name"][: -len(".zip")] for r in rows if r["name"].endswith("_sync.zip")}
    calibs = {r["name"] for r in rows if r["name"].endswith("_calib.zip")}
    assert len(drives) == 61 and len(rows) == 66
    assert train | val | excluded == drives
    assert calibs == {f"{d[:10]}_calib.zip" for d in drives}
    for row in rows:
        if row["name"].endswith("_sync.zip"):
            drive = row["name"][: -len(".zip")]
            stem = drive[: -len("_sync")]
            assert row["url"] == f"https://s3.eu-central-1.amazonaws.com/avg-kitti/raw_data/{stem}/{drive}.zip"


def test_train_scene_order_is_the_released_file_order():
    scenes = _lines("kitti_train_scenes.txt")
    assert scenes[0] == "2011_09_30_drive_0028_sync" and scenes[-1] == "2011_09_26_drive_0060_sync"


def test_kitti2015_val_ids():
    ids = [int(x) for x in _lines("kitti2015_val_ids.txt")]
    jsonschema.validate(ids, _schema("manifest_kitti2015_ids.schema.yaml"))
    assert len(ids) == 40 and ids[0] == 2 and ids[-1] == 199


def test_train_mapping_drives_are_exactly_the_excluded_scenes():
    lines = _lines("train_mapping.txt")
    jsonschema.validate(lines, _schema("manifest_train_mapping.schema.yaml"))
    mapped = [line.split() for line in lines if line]
    assert len(lines) == 200 and len(mapped) == 142
    assert lines[10] == "2011_09_26 2011_09_26_drive_0009_sync 0000000384"
    for date, drive, _ in mapped:
        assert drive.startswith(date + "_drive_")
    assert {drive for _, drive, _ in mapped} == set(_lines("kitti_excluded_scenes.txt"))
