"""Extract stage: merge into date folders, idempotence, zip-slip / symlink refusal, CRC failures."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import stat
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from mmsf.commands import extract as extract_cmd
from mmsf.data.acquire.extract import extract_archives

DATE = "2011_09_26"
DRIVE = f"{DATE}_drive_0001_sync"


def png(seed: int) -> bytes:
    img = np.random.default_rng(seed).integers(0, 256, size=(8, 16, 3), dtype=np.uint8)
    return cv2.imencode(".png", img)[1].tobytes()


def write_zip(path: Path, members: dict[str, bytes], *, method=zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(path, "w", method) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def kitti_zips(folder: Path) -> dict[str, dict[str, bytes]]:
    folder.mkdir(parents=True, exist_ok=True)
    members = {
        f"{DATE}_calib.zip": {f"{DATE}/calib_cam_to_cam.txt": b"S_rect_02: 16 8\n"},
        f"{DRIVE}.zip": {f"{DATE}/{DRIVE}/image_02/data/{i:010d}.png": png(i) for i in range(2)}
        | {f"{DATE}/{DRIVE}/image_02/timestamps.txt": b"t0\nt1\n"},
    }
    for name, content in members.items():
        write_zip(folder / name, content)
    return members


def test_merge_into_date_folder_and_skip(tmp_path):
    members = kitti_zips(tmp_path / "dl")
    root = tmp_path / "raw"
    report = extract_archives(archives_dir=tmp_path / "dl", out_root=root, progress=False)
    for content in members.values():
        for name, data in content.items():
            assert (root / name).read_bytes() == data
    assert sorted(p.name for p in root.iterdir()) == [".extracted", DATE]  # no temp folders left
    marker = json.loads((root / ".extracted" / f"{DRIVE}.zip.json").read_text())
    assert marker["sha256"] == hashlib.sha256((tmp_path / "dl" / f"{DRIVE}.zip").read_bytes()).hexdigest()
    assert not any(r["skipped"] for r in report["archives"].values())
    frame = root / DATE / DRIVE / "image_02" / "data" / "0000000000.png"
    before = frame.stat().st_mtime_ns
    again = extract_archives(archives_dir=tmp_path / "dl", out_root=root, progress=False)
    assert all(r["skipped"] for r in again["archives"].values()) and frame.stat().st_mtime_ns == before
    os.utime(tmp_path / "dl" / f"{DRIVE}.zip", ns=(1, 1))  # touched, same bytes: still skipped
    assert extract_archives(archives_dir=tmp_path / "dl", out_root=root, progress=False)["archives"][
        f"{DRIVE}.zip"]["skipped"]


def test_changed_archive_is_reextracted(tmp_path):
    kitti_zips(tmp_path / "dl")
    root = tmp_path / "raw"
    extract_archives(archives_dir=tmp_path / "dl", out_root=root, progress=False)
    new = {f"{DATE}/{DRIVE}/image_02/data/0000000000.png": png(99)}
    write_zip(tmp_path / "dl" / f"{DRIVE}.zip", new)
    report = extract_archives(archives_dir=tmp_path / "dl", out_root=root, progress=False)
    assert not report["archives"][f"{DRIVE}.zip"]["skipped"]
    assert report["archives"][f"{DATE}_calib.zip"]["skipped"]
    data = root / DATE / DRIVE / "image_02" / "data"
    assert (data / "0000000000.png").read_bytes() == png(99)
    assert not (data / "0000000001.png").exists()  # only the old version had it
    assert (root / DATE / "calib_cam_to_cam.txt").exists()


def zip_with_symlink(path: Path) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(f"{DATE}/ok.txt", b"fine")
        info = zipfile.ZipInfo(f"{DATE}/link")
        info.external_attr = (stat.S_IFLNK | 0o777) << 16
        zf.writestr(info, "/etc/passwd")
    return path


@pytest.mark.parametrize("member,problem", [
    ("../evil.txt", "'..' component"),
    (f"{DATE}/../../evil.txt", "'..' component"),
    ("/tmp/evil.txt", "absolute path"),
    ("C:/evil.txt", "absolute path"),
    ("..\\evil.txt", "'..' component"),
    (None, "symbolic link"),
])
def test_unsafe_members_are_refused(tmp_path, member, problem):
    dl = tmp_path / "dl"
    dl.mkdir()
    if member is None:
        archive, member = zip_with_symlink(dl / "bad.zip"), f"{DATE}/link"
    else:
        archive = write_zip(dl / "bad.zip", {f"{DATE}/ok.txt": b"fine", member: b"evil"})
    root = tmp_path / "deep" / "raw"
    with pytest.raises(ValueError, match=re.escape(f"{archive}: refusing member {member!r}: ") + ".*"
                       + re.escape(problem)):
        extract_archives(archives_dir=dl, out_root=root, progress=False)
    assert not (root / DATE / "ok.txt").exists()  # nothing of a refused archive is written
    assert not (tmp_path / "deep" / "evil.txt").exists() and not (tmp_path / "evil.txt").exists()
    assert not (root / ".extracted" / "bad.zip.json").exists()


def test_crc_failure_extracts_nothing(tmp_path):
    dl = tmp_path / "dl"
    dl.mkdir()
    archive = write_zip(dl / "bad.zip", {f"{DATE}/a.bin": b"A" * 1000, f"{DATE}/b.bin": os.urandom(1000)},
                        method=zipfile.ZIP_STORED)
    blob = bytearray(archive.read_bytes())
    blob[blob.index(b"AAAA") + 10] ^= 0x01
    archive.write_bytes(bytes(blob))
    root = tmp_path / "raw"
    with pytest.raises(ValueError, match=rf"{archive}: corrupt zip archive .*CRC"):
        extract_archives(archives_dir=dl, out_root=root, progress=False)
    assert sorted(p.name for p in root.iterdir()) == [".extracted"]  # only the tree's lock file
    assert sorted(p.name for p in (root / ".extracted").iterdir()) == [".lock"]


def run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    extract_cmd.add_arguments(parser)
    return extract_cmd.run(parser.parse_args(argv))


def test_cli_with_manifest(tmp_path, capsys):
    kitti_zips(tmp_path / "dl")
    calib = tmp_path / "dl" / f"{DATE}_calib.zip"
    sha = hashlib.sha256(calib.read_bytes()).hexdigest()
    manifest = tmp_path / "m.tsv"
    manifest.write_text(f"name\turl\tsize\tsha256\n{calib.name}\tx\t\t{sha}\n")
    argv = ["--archives", str(tmp_path / "dl"), "--out", str(tmp_path / "raw"), "--no-progress"]
    assert run_cli(argv + ["--manifest", str(manifest)]) == 0
    assert "1 archives" in capsys.readouterr().out
    assert (tmp_path / "raw" / DATE / "calib_cam_to_cam.txt").exists()
    assert not (tmp_path / "raw" / DATE / DRIVE).exists()  # not in the manifest
    manifest.write_text(f"name\turl\tsize\tsha256\n{calib.name}\tx\t\t{'0' * 64}\nmissing.zip\tx\t\t\n")
    with pytest.raises(FileNotFoundError, match="missing: missing.zip"):
        run_cli(argv + ["--manifest", str(manifest)])
    manifest.write_text(f"name\turl\tsize\tsha256\n{calib.name}\tx\t\t{'0' * 64}\n")
    with pytest.raises(ValueError, match="differs from the manifest"):
        run_cli(argv + ["--manifest", str(manifest)])
