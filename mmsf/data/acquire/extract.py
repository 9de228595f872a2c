"""Extract stage: unpack verified zips into a KITTI raw tree, safely and idempotently.

Tree written (``out_root``)::

    out_root/<date>/calib_cam_to_cam.txt ...          from <date>_calib.zip
    out_root/<date>/<date>_drive_<NNNN>_sync/...      from <date>_drive_<NNNN>_sync.zip (same <date>/: merged)
    out_root/.extracted/<archive>.json                per-archive marker: sha256, size, mtime, files
    out_root/.extracted/extract_report.json           the stage's "done" file

Every member is checked before anything is written: a name that would land outside ``out_root``
(``../``, an absolute path, a drive letter) or a symlink / special file (zip ``external_attr``) makes
the archive refused, naming archive and member. Members are first written into a temporary folder
inside ``out_root`` (same file system) and renamed into place once the whole archive extracted
cleanly (``ZipExtFile`` checks every member's CRC), so a crash never leaves a half-extracted
archive looking done. A re-run skips archives whose marker matches; a changed archive is
re-extracted and the files only the old version had are removed.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import stat
import tempfile
import time
import zipfile
from pathlib import Path, PurePosixPath

from tqdm import tqdm

from mmsf.utils.io import atomic_write_json, file_sha256, read_json

log = logging.getLogger(__name__)

MARKER_DIR = ".extracted"
REPORT_NAME = "extract_report.json"
CHUNK_BYTES = 1 << 20
_DRIVE_LETTER = re.compile(r"^[A-Za-z]:")


def safe_members(zf: zipfile.ZipFile, archive: str) -> list[zipfile.ZipInfo]:
    """All members of ``zf``, refusing unsafe ones: ValueError naming ``archive`` and the member.

    Also refused: two members that land on the same path (a zip may hold one name twice; the second
    would overwrite the first, or fail half-way with one of them moved into place) and a file whose
    path is another member's folder.
    """
    members = []
    files: dict[str, str] = {}  # normalised path -> the member's name
    folders: set[str] = set()
    for info in zf.infolist():
        name = info.filename
        parts = re.split(r"[/\\]", name)
        mode = info.external_attr >> 16
        if not name or "\x00" in name:
            problem = "an empty or NUL-containing name"
        elif name.startswith(("/", "\\")) or _DRIVE_LETTER.match(name):
            problem = "an absolute path"
        elif ".." in parts:
            problem = "a '..' component (would land outside the target)"
        elif stat.S_ISLNK(mode):
            problem = "a symbolic link"
        elif stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):
            problem = f"a special file (mode {oct(mode)})"
        else:
            rel = "/".join(p for p in parts if p not in ("", "."))
            parents = ["/".join(rel.split("/")[:i]) for i in range(1, rel.count("/") + 1)]
            clash = next((files[p] for p in parents if p in files), None)
            if info.is_dir() or not rel:
                folders.update([*parents, rel])
                problem = None if rel not in files else f"a folder named like the file {files[rel]!r}"
            elif rel in files:
                problem = f"a second member at the same path as {files[rel]!r} (duplicate name)"
            elif rel in folders:
                problem = "a file at a path other members use as a folder"
            else:
                files[rel] = name
                folders.update(parents)
                problem = None
            if problem is None and clash is not None:
                problem = f"a path inside {clash!r}, which is a file"
            if problem is None:
                members.append(info)
                continue
        raise ValueError(f"{archive}: refusing member {name!r}: {problem}")
    return members


def _unpack(zf: zipfile.ZipFile, members: list[zipfile.ZipInfo], tmp: Path, bar) -> list[str]:
    """Write ``members`` under ``tmp``; return the relative paths of the regular files."""
    files = []
    for info in members:
        rel = PurePosixPath(*[p for p in info.filename.split("/") if p not in ("", ".")])
        target = tmp / rel
        if info.is_dir() or not rel.parts:
            target.mkdir(parents=True, exist_ok=True)
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        with zf.open(info) as src, open(target, "wb") as dst:  # a bad CRC raises at the member's end
            while chunk := src.read(CHUNK_BYTES):
                dst.write(chunk)
                bar.update(len(chunk))
        files.append(str(rel))
    return files


def _move_into_place(tmp: Path, out_root: Path, files: list[str], archive: str) -> None:
    for rel in files:
        dest = out_root / rel
        if dest.is_dir():
            raise ValueError(f"{archive}: member {rel!r} is a file but {dest} is a directory")
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp / rel, dest)


def extract_archive(*, archive: Path, out_root: Path, expected_sha256: str | None = None, bar=None) -> dict:
    """Extract one zip into ``out_root`` unless its marker says it is already there; return its row."""
    start = time.perf_counter()
    marker_path = out_root / MARKER_DIR / (archive.name + ".json")
    st = archive.stat()
    marker = read_json(marker_path) if marker_path.exists() else None
    if marker and marker.get("size") == st.st_size and marker.get("mtime_ns") == st.st_mtime_ns and (
            expected_sha256 in (None, marker.get("sha256"))):
        return {"sha256": marker["sha256"], "files": len(marker["files"]), "skipped": True, "seconds": 0.0}
    sha = file_sha256(archive)
    if expected_sha256 is not None and sha != expected_sha256:
        raise ValueError(f"{archive}: sha256 {sha} differs from the manifest's {expected_sha256}")
    if marker and marker.get("sha256") == sha:  # same bytes, only touched: refresh the marker
        atomic_write_json(marker_path, {**marker, "size": st.st_size, "mtime_ns": st.st_mtime_ns})
        return {"sha256": sha, "files": len(marker["files"]), "skipped": True, "seconds": 0.0}
    for stale in out_root.glob(f".extract-{archive.name}-*"):  # left by a crashed run
        shutil.rmtree(stale, ignore_errors=True)
    bar = bar if bar is not None else tqdm(disable=True)
    try:
        with zipfile.ZipFile(archive) as zf:
            members = safe_members(zf, str(archive))
            tmp = Path(tempfile.mkdtemp(prefix=f".extract-{archive.name}-", dir=out_root))
            try:
                files = _unpack(zf, members, tmp, bar)
                _move_into_place(tmp, out_root, files, str(archive))
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
    except (zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{archive}: corrupt zip archive ({exc})") from None
    if marker:  # files only the previous version of this archive had
        for rel in set(marker.get("files", [])) - set(files):
            with contextlib.suppress(FileNotFoundError):
                (out_root / rel).unlink()
    atomic_write_json(marker_path, {"archive": archive.name, "sha256": sha, "size": st.st_size,
                                    "mtime_ns": st.st_mtime_ns, "files": sorted(files)})
    seconds = round(time.perf_counter() - start, 3)
    return {"sha256": sha, "files": len(files), "skipped": False, "seconds": seconds}


def list_archives(archives_dir: Path, names: list[str] | None) -> list[Path]:
    """The zips to extract: ``names`` (each must exist) or every ``*.zip`` in ``archives_dir``."""
    if not archives_dir.is_dir():
        raise FileNotFoundError(f"{archives_dir}: archive folder not found")
    if names is None:
        found = sorted(p for p in archives_dir.glob("*.zip") if p.is_file() and not p.name.startswith("."))
        if not found:
            raise FileNotFoundError(f"{archives_dir}: no .zip archives found")
        return found
    missing = [n for n in names if not (archives_dir / n).is_file()]
    if missing:
        raise FileNotFoundError(f"{archives_dir}: archives named in the manifest are missing: "
                                f"{', '.join(missing)}")
    return [archives_dir / n for n in names]


def extract_archives(*, archives_dir: str | Path, out_root: str | Path, names: list[str] | None = None,
                     expected_sha256: dict[str, str] | None = None, progress: bool = True) -> dict:
    """Extract the archives (all ``*.zip`` or ``names``) into ``out_root``; write and return the report."""
    archives_dir, out_root = Path(archives_dir), Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    archives = list_archives(archives_dir, names)
    expected_sha256 = expected_sha256 or {}
    results = {}
    with tqdm(unit="B", unit_scale=True, unit_divisor=1024, desc="extract", disable=not progress) as bar:
        for archive in archives:
            row = extract_archive(archive=archive, out_root=out_root,
                                  expected_sha256=expected_sha256.get(archive.name), bar=bar)
            results[archive.name] = row
            if not row["skipped"]:
                log.info("%s: %d files extracted into %s", archive.name, row["files"], out_root)
    report = {"archives": results, "out_root": str(out_root)}
    atomic_write_json(out_root / MARKER_DIR / REPORT_NAME, report)
    return report
