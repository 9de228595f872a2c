"""Archive manifests: which archives a stage needs, where they come from, and what they must hash to.

Format (tab-separated, UTF-8, one header line)::

    name<TAB>url<TAB>size<TAB>sha256
    2011_09_26_calib.zip<TAB>https://.../2011_09_26_calib.zip<TAB>4068<TAB>
    2011_09_26_drive_0001_sync.zip<TAB>2011_09_26_drive_0001/2011_09_26_drive_0001_sync.zip<TAB><TAB>

``url`` is absolute (``http://``, ``https://``, ``file://``) or relative to a base URL given at run
time (``--base-url``: http(s)://, file:// or a plain local directory, e.g. a mirror on a shared disk);
with a base URL, absolute urls are replaced by ``<base>/<name>`` (see :func:`resolve_url`).
``size`` (bytes) and ``sha256`` (64 hex digits) may be empty when unknown: KITTI publishes no
checksums, so the download stage records them on the first good download.
Blank lines and lines starting with ``#`` are ignored.

Also here: ``sha256.tsv`` (``name<TAB>sha256``, the hashes the download stage recorded; read and
rewritten under a file lock by :class:`Sha256Record`) and ``mmsf.utils.io.file_sha256``.
"""

from __future__ import annotations

import contextlib
import fcntl
import re
import threading
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from mmsf.utils.io import atomic_write_text, read_lines

HEADER = ("name", "url", "size", "sha256")
SHA256_RE = re.compile(r"^[0-9a-f]{64}$")
# Archive names become file names in the download folder: no separators, no hidden/relative names.
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")
ABSOLUTE_SCHEMES = ("http", "https", "file")
SHA_NAME = "sha256.tsv"  # hashes recorded by the download stage, next to the archives


@dataclass(frozen=True)
class ArchiveEntry:
    """One manifest row. ``size``/``sha256`` are None when the manifest leaves them empty."""

    name: str
    url: str
    size: int | None
    sha256: str | None
    source: str  # "<manifest path>:<line>", for error messages


def _parse_row(fields: list[str], where: str) -> ArchiveEntry:
    if len(fields) != len(HEADER):
        raise ValueError(f"{where}: expected {len(HEADER)} tab-separated fields {HEADER}, got {len(fields)}")
    name, url, size_text, sha = (f.strip() for f in fields)
    if not NAME_RE.match(name):
        raise ValueError(f"{where}: bad archive name {name!r} (a plain file name is required)")
    if not url:
        raise ValueError(f"{where}: empty url for archive {name!r}")
    scheme = urllib.parse.urlsplit(url).scheme.lower()
    if scheme and scheme not in ABSOLUTE_SCHEMES:
        raise ValueError(f"{where}: url scheme {scheme!r} not supported "
                         "(use http, https, file or a path relative to --base-url)")
    size = None
    if size_text:
        if not size_text.isdigit():
            raise ValueError(f"{where}: size {size_text!r} of {name!r} is not a non-negative integer")
        size = int(size_text)
    sha = sha.lower()
    if sha and not SHA256_RE.match(sha):
        raise ValueError(f"{where}: sha256 {sha!r} of {name!r} is not 64 hex digits")
    return ArchiveEntry(name=name, url=url, size=size, sha256=sha or None, source=where)


def read_manifest(path: str | Path) -> list[ArchiveEntry]:
    """Read and check an archive manifest TSV; errors name the file and line."""
    path = Path(path)
    lines = read_lines(path, what="archive manifest")
    rows = [(n, line) for n, line in enumerate(lines, 1)
            if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise ValueError(f"{path}: empty archive manifest (expected header {'<TAB>'.join(HEADER)})")
    header_line, header = rows[0]
    if tuple(f.strip() for f in header.split("\t")) != HEADER:
        raise ValueError(f"{path}:{header_line}: header must be {'<TAB>'.join(HEADER)}, got {header!r}")
    entries: list[ArchiveEntry] = []
    seen: dict[str, str] = {}
    for n, line in rows[1:]:
        entry = _parse_row(line.split("\t"), f"{path}:{n}")
        if entry.name in seen:
            raise ValueError(f"{path}:{n}: duplicate archive name {entry.name!r} "
                             f"(first at {seen[entry.name]})")
        seen[entry.name] = entry.source
        entries.append(entry)
    if not entries:  # a truncated manifest would otherwise "download" nothing and report success
        raise ValueError(f"{path}: manifest lists no archives (only the header line)")
    return entries


def select_entries(entries: list[ArchiveEntry], only: list[str] | None) -> list[ArchiveEntry]:
    """Entries named in ``only`` (all when None); an unknown name is an error."""
    if not only:
        return list(entries)
    by_name = {e.name: e for e in entries}
    unknown = [n for n in only if n not in by_name]
    if unknown:
        raise ValueError(f"--only names not in the manifest: {', '.join(unknown)}")
    return [by_name[n] for n in dict.fromkeys(only)]


def resolve_url(entry: ArchiveEntry, base_url: str | None) -> str:
    """Where to fetch ``entry`` from.

    Without ``base_url``: the entry's own URL (a relative one is an error). With ``base_url``
    (http(s)://, file:// or a plain directory, made a file:// URL) the base decides where archives
    come from: a relative url is joined onto it, and an absolute one is replaced by
    ``<base_url>/<name>`` — a flat mirror folder, such as the one a user fills with archives
    downloaded in a browser from behind KITTI's login page.
    """
    absolute = bool(urllib.parse.urlsplit(entry.url).scheme)
    if not base_url:
        if absolute:
            return entry.url
        raise ValueError(f"{entry.source}: url {entry.url!r} of {entry.name!r} is relative "
                         "and no --base-url was given")
    if not urllib.parse.urlsplit(base_url).scheme:
        base_url = Path(base_url).resolve().as_uri()
    if not base_url.endswith("/"):
        base_url += "/"
    # Each path component is quoted so names with spaces or '+' survive; '/' separates folders.
    url = urllib.parse.urljoin(base_url, urllib.parse.quote(entry.name if absolute else entry.url))
    if not _inside(url, base_url):
        raise ValueError(f"{entry.source}: url {entry.url!r} of {entry.name!r} resolves to {url}, outside "
                         f"--base-url {base_url}; refusing it (a relative url must stay under the base)")
    return url


def _inside(url: str, base_url: str) -> bool:
    """Whether ``url`` (dot segments already resolved by ``urljoin``) lies under ``base_url`` (ends
    with '/'): same scheme and host, and its path starts with the base's path. Catches ``../``,
    ``/abs/path`` and ``//other-host/`` relative urls."""
    u, b = urllib.parse.urlsplit(url), urllib.parse.urlsplit(base_url)
    if (u.scheme.lower(), u.netloc.lower()) != (b.scheme.lower(), b.netloc.lower()):
        return False
    segments = urllib.parse.unquote(u.path).split("/")
    return u.path.startswith(b.path) and ".." not in segments


def file_url_path(url: str) -> Path | None:
    """The file a file:// URL points at (None for other schemes)."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme.lower() != "file":
        return None
    return Path(urllib.request.url2pathname(parts.path))


class Sha256Record:
    """``sha256.tsv`` shared by threads and processes: flock + atomic rewrite on every update."""

    def __init__(self, out_dir: str | Path):
        self.path = Path(out_dir) / SHA_NAME
        self._lock_path = Path(out_dir) / f".{SHA_NAME}.lock"
        self._thread_lock = threading.Lock()

    @contextlib.contextmanager
    def _locked(self):
        with self._thread_lock, open(self._lock_path, "a") as fh:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh.fileno(), fcntl.LOCK_UN)

    def _read(self) -> dict[str, str]:
        if not self.path.exists():
            return {}
        table = {}
        for n, line in enumerate(self.path.read_text(encoding="utf-8").splitlines(), 1):
            if not line.strip():
                continue
            parts = line.split("\t")
            if len(parts) != 2 or not re.fullmatch(r"[0-9a-f]{64}", parts[1].strip()):
                raise ValueError(f"{self.path}:{n}: expected 'name<TAB>sha256', got {line!r}")
            table[parts[0].strip()] = parts[1].strip()
        return table

    def get(self, name: str) -> str | None:
        with self._locked():
            return self._read().get(name)

    def record(self, name: str, sha256: str) -> None:
        with self._locked():
            table = self._read()
            if table.get(name) == sha256:
                return
            table[name] = sha256
            atomic_write_text(self.path, "".join(f"{k}\t{v}\n" for k, v in sorted(table.items())))
