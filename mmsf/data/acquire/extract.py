"""Extract stage: unpack verified zips into a KITTI raw tree, safely and idempotently.

Tree written (``out_root``)::

    out_root/<date>/calib_cam_to_cam.txt ...          from <date>_calib.zip
    out_root/<date>/<date>_drive_<NNNN>_sync/...      from <date>_drive_<NNNN>_sync.zip (same <date>/: merged)
    out_root/.extracted/<archive>.json                per-archive marker: sha256, size, mtime, files
    out_root/.extracted/extract_report.json           the stage's "done" file
    out_root/.extracted/.lock                         flock held by the one extract writing the tree

Every member is checked before anything is written: a name that would land outside ``out_root``
(``../``, an absolute path, a drive letter) or a symlink / special file (zip ``external_attr``) makes
the archive refused, naming archive and member. Members are first written into a temporary folder
inside ``out_root`` (same file system) and renamed into place once the whole archive extracted
cleanly (``ZipExtFile`` checks every member's CRC), so a crash never leaves a half-extracted
archive looking done. The temporary folder is named ``.extract-<archive>-<pid>.<origin>-*`` and only
removed by a later run when its process is provably gone (``mmsf.utils.liveness``). A re-run skips
archives whose marker matches after checking the tree against the member list (a deleted or
truncated file is extracted again); a changed archive is re-extracted and the files only the old
version had are removed.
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
from mmsf.utils.liveness import TOKEN_RE, exclusive_lock, holder_is_gone, holder_token

log = logging.getLogger(__name__)

MARKER_DIR = ".extracted"
REPORT_NAME = "extract_report.json"
LOCK_NAME = ".lock"  # in MARKER_DIR, held while an extract writes the tree
STAGING_PREFIX = ".extract-"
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


def _member_path(info: zipfile.ZipInfo) -> PurePosixPath:
    return PurePosixPath(*[p for p in info.filename.split("/") if p not in ("", ".")])


def _unpack(zf: zipfile.ZipFile, members: list[zipfile.ZipInfo], tmp: Path, bar) -> list[str]:
    """Write ``members`` under ``tmp``; return the relative paths of the regular files."""
    files = []
    for info in members:
        rel = _member_path(info)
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


def _missing_or_wrong(members: list[zipfile.ZipInfo], out_root: Path) -> list[zipfile.ZipInfo]:
    """Members not in the tree as they are in the archive: a file missing, not a regular file, or of
    another size than the central directory records; a folder missing. One ``lstat`` per member."""
    bad = []
    for info in members:
        rel = _member_path(info)
        try:
            st = os.lstat(out_root / rel)
        except FileNotFoundError:
            bad.append(info)
            continue
        if info.is_dir() or not rel.parts:
            if not stat.S_ISDIR(st.st_mode):
                bad.append(info)
        elif not stat.S_ISREG(st.st_mode) or st.st_size != info.file_size:
            bad.append(info)
    return bad


def _read_marker(marker_path: Path) -> dict | None:
    """The archive's marker, or None when absent or unusable (then the archive is extracted again)."""
    if not marker_path.exists():
        return None
    try:
        marker = read_json(marker_path)
    except (OSError, ValueError) as exc:
        log.warning("%s: unreadable extraction marker (%s); extracting the archive again", marker_path, exc)
        return None
    fields = {"sha256": str, "size": int, "mtime_ns": int, "files": list}
    if not isinstance(marker, dict) or not all(isinstance(marker.get(k), t) for k, t in fields.items()):
        log.warning("%s: extraction marker lacks or mistypes one of %s; extracting the archive again",
                    marker_path, sorted(fields))
        return None
    return marker


def remove_stale_staging(out_root: Path) -> list[Path]:
    """Remove staging folders (``.extract-<archive>-<pid>.<origin>-*``) whose extractor died here.

    Only a folder whose process ran on this host, boot and PID namespace and is gone is removed
    (``mmsf.utils.liveness.holder_is_gone``); a live run's folder, or one from another container or
    node sharing the tree, is left alone.
    """
    removed = []
    pattern = re.compile(rf"^{re.escape(STAGING_PREFIX)}.+-{TOKEN_RE.pattern}-[^-]*$")
    for entry in sorted(out_root.glob(STAGING_PREFIX + "*")):
        m = pattern.match(entry.name)
        if m is None:
            log.warning("%s: staging folder of an older mmsf extract whose owner cannot be told; left "
                        "alone (remove it by hand when no extract is running)", entry)
        elif holder_is_gone(int(m.group(1)), m.group(2)):
            shutil.rmtree(entry, ignore_errors=True)
            log.warning("%s: removed the staging folder of a killed extract (process %s)", entry, m.group(1))
            removed.append(entry)
    return removed


def _extract_members(zf: zipfile.ZipFile, members: list[zipfile.ZipInfo], *, archive: Path,
                     out_root: Path, bar) -> None:
    """Unpack ``members`` into a staging folder of this process, then rename them into ``out_root``."""
    tmp = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{archive.name}-{holder_token()}-", dir=out_root))
    try:
        files = _unpack(zf, members, tmp, bar)
        _move_into_place(tmp, out_root, files, str(archive))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for info in members:  # folder members (empty ones are not created by moving the files)
        if info.is_dir():
            (out_root / _member_path(info)).mkdir(parents=True, exist_ok=True)


def _row(sha: str, files: int, start: float, *, skipped: bool, repaired: int = 0) -> dict:
    return {"sha256": sha, "files": files, "skipped": skipped, "repaired": repaired,
            "seconds": round(time.perf_counter() - start, 3)}


def extract_archive(*, archive: Path, out_root: Path, expected_sha256: str | None = None, bar=None) -> dict:
    """Extract one zip into ``out_root``; return its row.

    An archive whose marker matches (same bytes) is not extracted again, but the tree is checked
    against the archive's member list (names, kinds, sizes from the central directory): members
    missing or changed on disk are extracted again (``repaired`` in the row).
    """
    start = time.perf_counter()
    marker_path = out_root / MARKER_DIR / (archive.name + ".json")
    st = archive.stat()
    marker = _read_marker(marker_path)
    same = marker is not None and marker["size"] == st.st_size and marker["mtime_ns"] == st.st_mtime_ns \
        and expected_sha256 in (None, marker["sha256"])
    sha = marker["sha256"] if same else file_sha256(archive)
    if expected_sha256 is not None and sha != expected_sha256:
        raise ValueError(f"{archive}: sha256 {sha} differs from the manifest's {expected_sha256}")
    if not same and marker is not None and marker["sha256"] == sha:  # same bytes, only touched
        atomic_write_json(marker_path, {**marker, "size": st.st_size, "mtime_ns": st.st_mtime_ns})
        same = True
    bar = bar if bar is not None else tqdm(disable=True)
    try:
        with zipfile.ZipFile(archive) as zf:
            members = safe_members(zf, str(archive))
            files = [str(_member_path(i)) for i in members if not (i.is_dir() or not _member_path(i).parts)]
            todo = _missing_or_wrong(members, out_root) if same else members
            if same and not todo:
                return _row(sha, len(files), start, skipped=True)
            if same:
                log.warning("%s: %d of its %d members are missing or differ in %s (e.g. %s); extracting "
                            "them again", archive.name, len(todo), len(members), out_root, todo[0].filename)
            _extract_members(zf, todo, archive=archive, out_root=out_root, bar=bar)
    except (zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{archive}: corrupt zip archive ({exc})") from None
    if same:
        return _row(sha, len(files), start, skipped=True, repaired=len(todo))
    if marker:  # files only the previous version of this archive had
        for rel in set(marker["files"]) - set(files):
            with contextlib.suppress(FileNotFoundError):
                (out_root / rel).unlink()
    atomic_write_json(marker_path, {"archive": archive.name, "sha256": sha, "size": st.st_size,
                                    "mtime_ns": st.st_mtime_ns, "files": sorted(files)})
    return _row(sha, len(files), start, skipped=False)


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
    # One extract per tree at a time: a second one waits, then finds the archives there (and checks
    # the tree). Staging folders carry pid.origin, so even without a working lock (a file system
    # without flock) no run removes another's live staging folder.
    with exclusive_lock(out_root / MARKER_DIR / LOCK_NAME, what="mmsf extract"):
        remove_stale_staging(out_root)
        return _extract_locked(archives, out_root, expected_sha256 or {}, progress)


def _extract_locked(archives: list[Path], out_root: Path, expected_sha256: dict[str, str],
                    progress: bool) -> dict:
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
