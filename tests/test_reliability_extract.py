"""Extract under concurrency and after damage: two extracts into one tree both succeed (the second
waits, neither deletes the other's live staging folder), and a file deleted or truncated after
extraction is restored by the next run instead of being reported "already there"."""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

from mmsf.commands import extract as extract_cmd
from mmsf.data.acquire.extract import extract_archives

REPO = Path(__file__).resolve().parents[1]
DATE = "2011_09_26"
DRIVE = f"{DATE}_drive_0001_sync"


def _many_files_zip(path: Path, count: int, size: int = 2048) -> dict[str, bytes]:
    """A stored zip of ``count`` small members: extracting it takes a while (one file each)."""
    rng = np.random.default_rng(0)
    members = {f"{DATE}/{DRIVE}/image_02/data/{i:010d}.bin": rng.bytes(size) for i in range(count)}
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return members


def test_two_extracts_into_one_tree_at_once(tmp_path, caplog):
    dl, root = tmp_path / "dl", tmp_path / "raw"
    dl.mkdir()
    members = _many_files_zip(dl / f"{DRIVE}.zip", 3000)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    first = subprocess.Popen([sys.executable, "-m", "mmsf", "extract", "--archives", str(dl), "--out",
                              str(root), "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, env=env)
    deadline = time.monotonic() + 120
    while not any(root.glob(".extract-*")):  # the first run is writing its staging folder
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()
        time.sleep(0.002)
    with caplog.at_level(logging.WARNING):
        second = extract_archives(archives_dir=dl, out_root=root, progress=False)
    out, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    assert "1 archives" in out
    assert "waiting for it to finish" in caplog.text  # the second run waited for the first
    assert second["archives"][f"{DRIVE}.zip"]["skipped"]  # and then found the archive there
    assert not any(root.glob(".extract-*"))
    for name, data in members.items():
        assert (root / name).read_bytes() == data


def _run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    extract_cmd.add_arguments(parser)
    return extract_cmd.run(parser.parse_args(argv))


def test_a_deleted_or_truncated_file_is_restored(tmp_path, capsys):
    dl, root = tmp_path / "dl", tmp_path / "raw"
    dl.mkdir()
    members = _many_files_zip(dl / f"{DRIVE}.zip", 4)
    argv = ["--archives", str(dl), "--out", str(root), "--no-progress"]
    assert _run_cli(argv) == 0
    names = sorted(members)
    untouched = root / names[3]
    before = untouched.stat().st_mtime_ns
    (root / names[0]).unlink()
    (root / names[1]).write_bytes(members[names[1]][:100])  # truncated
    (root / names[2]).unlink()
    (root / names[2]).symlink_to(untouched)  # a link (to a file of the same size) in its place
    capsys.readouterr()
    assert _run_cli(argv) == 0
    out = capsys.readouterr().out
    assert "1 repaired (3 files restored)" in out and "0 already there" in out
    for name, data in members.items():
        assert (root / name).read_bytes() == data
    assert untouched.stat().st_mtime_ns == before  # only what was wrong is extracted again
    assert not any(root.glob(".extract-*"))
    report = extract_archives(archives_dir=dl, out_root=root, progress=False)  # now intact
    assert report["archives"][f"{DRIVE}.zip"] == {**report["archives"][f"{DRIVE}.zip"], "skipped": True,
                                                  "repaired": 0}


def test_a_removed_empty_folder_member_is_restored(tmp_path):
    dl, root = tmp_path / "dl", tmp_path / "raw"
    dl.mkdir()
    with zipfile.ZipFile(dl / "a.zip", "w") as zf:
        zf.writestr(f"{DATE}/empty/", b"")
        zf.writestr(f"{DATE}/file.txt", b"x")

    def repaired() -> int:
        report = extract_archives(archives_dir=dl, out_root=root, progress=False)
        return report["archives"]["a.zip"]["repaired"]

    repaired()
    (root / DATE / "empty").rmdir()
    assert repaired() == 1 and (root / DATE / "empty").is_dir()
    assert repaired() == 0
