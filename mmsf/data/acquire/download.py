"""Download stage: fetch the archives of a manifest, resumably, and prove each one is intact.

Folder written (``out_dir``)::

    out_dir/<name>                  finished archives (renamed into place only after every check)
    out_dir/.partial/<name>.part    bytes received so far (resumed with an HTTP Range request)
    out_dir/sha256.tsv              name<TAB>sha256 recorded on the first good download, enforced after
    out_dir/download_report.json    per archive: bytes, sha256, attempts, resumed, seconds (the "done" file)
    out_dir/.lock                   an flock held by the one run that writes here; a second waits

Checks per archive: body length against Content-Length / Content-Range and the manifest size, a
CRC-32 test of every zip member (inline while the bytes stream in, see ``zip_stream``, then
cross-checked against the central directory; ``ZipFile.testzip`` where the inline parser gives up),
sha256 against the manifest or the recorded value. A failed check re-fetches once from scratch,
then fails naming the archive. Transient network trouble (5xx, timeouts, resets, short bodies) is
retried with exponential backoff, resuming from the bytes already on disk. A partial left by an
earlier run is read back once through sha256 and the zip check before resuming. Only the standard
library speaks HTTP (no new dependency). The byte streaming itself (buffers, sha256 and write + CRC
on helper threads) lives in ``download_stream``.
"""

from __future__ import annotations

import hashlib
import http.client
import logging
import os
import re
import time
import urllib.error
import urllib.request
import zipfile
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from mmsf.data.acquire.download_stream import Pipeline, scan_file
from mmsf.data.acquire.manifest import ArchiveEntry, Sha256Record, file_url_path, resolve_url
from mmsf.data.acquire.zip_stream import ZipCorrupt, ZipStreamCheck
from mmsf.utils.io import atomic_write_json, read_json
from mmsf.utils.liveness import exclusive_lock

log = logging.getLogger(__name__)

LOCK_NAME = ".lock"

REPORT_NAME = "download_report.json"
PARTIAL_DIR = ".partial"
HTML_HINT = (
    "the server returned an HTML page (probably a login/registration page) instead of the archive; "
    "download the archive in a browser after logging in and put it in {out_dir}, "
    "or pass --base-url of a local mirror"
)
CONTENT_RANGE_RE = re.compile(r"^bytes (\d+)-(\d+)/(\d+|\*)$")


@dataclass(frozen=True)
class DownloadOptions:
    """Run-level knobs of the download stage."""

    jobs: int = 4
    retries: int = 5  # transient failures tolerated per fetch, after the first attempt
    timeout: float = 60.0  # socket timeout (seconds) for connect and each read
    backoff: float = 1.0  # first retry delay (seconds); doubles per retry, capped at 60 s
    progress: bool = True


class DownloadError(RuntimeError):
    """A permanent failure of one archive; the message names it."""


class _Transient(Exception):
    """Worth retrying (resuming from the bytes on disk)."""


class _Integrity(Exception):
    """The received bytes are wrong: re-fetch from scratch (once)."""


class _HtmlBody(Exception):
    """An HTML page arrived where an archive was expected (KITTI's login wall)."""


def _looks_like_html(head: bytes) -> bool:
    head = head.lstrip()[:64].lower()
    return head.startswith(b"<!doctype") or head.startswith(b"<html")


class _Fetcher:
    """Fetches one archive into its .part file (state: hasher over the bytes on disk)."""

    def __init__(self, *, entry: ArchiveEntry, url: str, part: Path, options: DownloadOptions, bar, out_dir):
        self.entry, self.url, self.part, self.options, self.bar = entry, url, part, options, bar
        self.out_dir = out_dir
        self.attempts = 0
        self.resumed = False
        self.total: int | None = None  # size announced by the source
        self.counted = 0  # bytes shown on the progress bar for this archive
        self._reset_state()

    def _reset_state(self) -> None:
        """Integrity state over zero bytes: sha256 and the inline zip CRC check (zips only)."""
        self.hasher = hashlib.sha256()
        self.zipcheck = ZipStreamCheck() if self.entry.name.lower().endswith(".zip") else None
        self.hashed = 0  # bytes the state covers; -1 after a failure left it out of step with the disk

    def _sync_hasher(self) -> int:
        """Make the state cover exactly the bytes on disk (re-scanning a partial from an earlier run).

        On a resume within this run the state already covers the partial; a partial left by an
        earlier run is read back once, through both sha256 and the zip check, so the CRC test
        still covers every byte of the finished archive.
        """
        size = self.part.stat().st_size if self.part.exists() else 0
        if size != self.hashed:
            self._reset_state()
            self.hashed = scan_file(self.part, hasher=self.hasher, zipcheck=self.zipcheck)
        return size

    def _progress(self, on_disk: int) -> None:
        self.bar.update(on_disk - self.counted)  # negative after a restart: the bar stays truthful
        self.counted = on_disk

    def restart(self) -> None:
        self.part.unlink(missing_ok=True)
        self._reset_state()
        self.total = None
        self._progress(0)

    def fetch(self) -> None:
        """Bring the .part file to the full length, retrying transient failures."""
        failures = 0
        while True:
            self.attempts += 1
            offset = self._sync_hasher()
            self._progress(offset)
            try:
                if file_url_path(self.url) is not None:
                    self._copy_local(offset)
                else:
                    self._get_http(offset)
                return
            except _HtmlBody:
                raise self._html_error() from None
            except _Transient as exc:
                failures += 1
                if failures > self.options.retries:
                    raise DownloadError(
                        f"{self.entry.name}: giving up after {self.attempts} attempts from {self.url}: {exc}"
                    ) from None
                delay = min(60.0, self.options.backoff * 2 ** (failures - 1))
                log.warning("%s: %s; retry %d/%d in %.1f s", self.entry.name, exc, failures,
                            self.options.retries, delay)
                time.sleep(delay)

    def _html_error(self) -> DownloadError:
        self.restart()
        return DownloadError(f"{self.entry.name} ({self.url}): " + HTML_HINT.format(out_dir=self.out_dir))

    def _copy_local(self, offset: int) -> None:
        src = file_url_path(self.url)
        if not src.is_file():
            raise DownloadError(f"{self.entry.name}: source file {src} not found")
        with open(src, "rb") as fh:
            self.total = os.fstat(fh.fileno()).st_size
            if offset > self.total:
                self.restart()
                offset = 0
            fh.seek(offset)
            self.resumed |= offset > 0
            self._stream(fh.readinto, offset, self.total - offset)

    def _get_http(self, offset: int) -> None:
        headers = {"User-Agent": "mmsf-download/1", "Accept-Encoding": "identity"}
        if offset:
            headers["Range"] = f"bytes={offset}-"
        request = urllib.request.Request(self.url, headers=headers)
        try:
            response = urllib.request.urlopen(request, timeout=self.options.timeout)
        except urllib.error.HTTPError as exc:
            self._http_error(exc, offset)  # raises, unless the partial already holds everything
            return
        except (urllib.error.URLError, http.client.HTTPException, OSError) as exc:
            raise _Transient(f"{type(exc).__name__}: {exc}") from None
        with response:
            if "text/html" in response.headers.get("Content-Type", "").lower():
                raise _HtmlBody
            length = response.headers.get("Content-Length")
            length = int(length) if length and length.isdigit() else None
            if response.status == 206:
                m = CONTENT_RANGE_RE.match(response.headers.get("Content-Range", ""))
                if not m or int(m.group(1)) != offset:
                    self.restart()
                    raise _Transient(f"unusable Content-Range {response.headers.get('Content-Range')!r}")
                self.total = int(m.group(3)) if m.group(3) != "*" else None
                self.resumed = True
            else:
                if offset:  # the server ignored Range: start over with the full body
                    self.restart()
                    offset = 0
                self.total = length
            self._stream(response.readinto1, offset, length)

    def _http_error(self, exc: urllib.error.HTTPError, offset: int):
        exc.close()
        if exc.code == 416 and offset:
            m = re.match(r"^bytes \*/(\d+)$", exc.headers.get("Content-Range", "") or "")
            if m and int(m.group(1)) == offset:  # the partial already holds everything
                self.total = offset
                return
            self.restart()
            raise _Transient("HTTP 416 (partial file does not fit the archive): restarting from scratch")
        if exc.code >= 500 or exc.code in (408, 429):
            raise _Transient(f"HTTP {exc.code} {exc.reason}")
        raise DownloadError(f"{self.entry.name}: HTTP {exc.code} {exc.reason} from {self.url}")

    def _stream(self, read_some, offset: int, expected: int | None) -> None:
        """Append the body to the .part file; a short body is transient (resume will continue).

        ``read_some(view)`` fills part of ``view`` (one recv for sockets) so that the bytes
        received before a timeout or reset are kept; buffers are written 1 MiB at a time.
        """
        received, error = 0, None
        with open(self.part, "ab" if offset else "wb", buffering=0) as fh:
            writer = Pipeline(fd=fh.fileno(), hasher=self.hasher, zipcheck=self.zipcheck)
            try:
                while error is None:
                    buf = writer.buffer()
                    view, filled, eof = memoryview(buf), 0, False
                    try:
                        while filled < len(buf) and not eof:
                            n = read_some(view[filled:])
                            filled += n or 0
                            eof = not n
                    except (http.client.HTTPException, OSError) as exc:
                        error = f"{type(exc).__name__} after {received + filled} body bytes: {exc}"
                    del view
                    if offset + received == 0 and filled and _looks_like_html(bytes(buf[:64])):
                        writer.release(buf)
                        raise _HtmlBody
                    if filled:
                        writer.submit(buf, filled)
                        received += filled
                        self._progress(offset + received)
                    else:
                        writer.release(buf)
                    if eof:
                        break
            finally:
                try:
                    writer.close()
                finally:  # a failed write or hash leaves the state out of step: re-scan next time
                    self.hashed = offset + received if writer.error is None else -1
        if error is not None:
            raise _Transient(error)
        if expected is not None and received < expected:
            raise _Transient(f"truncated body: {received} of {expected} bytes")


def check_archive(path: Path, *, name: str, size: int | None, sha256: str, expected_sha: str | None,
                  sha_source: str, zipcheck: ZipStreamCheck | None = None) -> None:
    """Raise _Integrity when ``path`` (already hashed to ``sha256``) is not the expected archive.

    ``zipcheck``: the inline CRC check fed with exactly the bytes of ``path``; where it is absent
    or inconclusive, the full ``ZipFile.testzip`` pass runs instead.
    """
    actual = path.stat().st_size
    if size is not None and actual != size:
        raise _Integrity(f"size {actual} bytes, manifest says {size}")
    if name.lower().endswith(".zip"):
        try:
            if zipcheck is not None and zipcheck.offset == actual and zipcheck.finish(path):
                bad = None
            else:
                if zipcheck is not None and zipcheck.unsupported:
                    log.info("%s: %s; running the full zip CRC test", name, zipcheck.unsupported)
                with zipfile.ZipFile(path) as zf:
                    bad = zf.testzip()
        except ZipCorrupt as exc:
            raise _Integrity(str(exc)) from None
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as exc:
            raise _Integrity(f"not a valid zip archive ({exc})") from None
        if bad is not None:
            raise _Integrity(f"CRC error in zip member {bad!r}")
    if expected_sha is not None and sha256 != expected_sha:
        hint = "" if sha_source.startswith("the manifest") else (
            "; if the archive was changed upstream on purpose, delete its line there")
        raise _Integrity(f"sha256 {sha256} differs from {expected_sha} recorded in {sha_source}{hint}")


def _previous_report(out_dir: Path) -> dict:
    path = out_dir / REPORT_NAME
    if not path.exists():
        return {}
    try:
        return read_json(path).get("archives", {})
    except (ValueError, AttributeError):
        log.warning("%s: unreadable previous report; archives will be re-verified", path)
        return {}


class _Downloader:
    """Runs the per-archive procedure; shared state: the sha256 record, the progress bar."""

    def __init__(self, *, out_dir: Path, base_url: str | None, options: DownloadOptions, bar):
        self.out_dir, self.base_url, self.options, self.bar = out_dir, base_url, options, bar
        self.record = Sha256Record(out_dir)
        self.previous = _previous_report(out_dir)
        (out_dir / PARTIAL_DIR).mkdir(parents=True, exist_ok=True)

    def _expected(self, entry: ArchiveEntry) -> tuple[str | None, str]:
        recorded = self.record.get(entry.name)
        if entry.sha256 is not None:
            if recorded is not None and recorded != entry.sha256:
                log.warning("%s: manifest sha256 %s differs from %s in %s; the manifest wins",
                            entry.name, entry.sha256, recorded, self.record.path)
            return entry.sha256, f"the manifest ({entry.source})"
        return recorded, str(self.record.path)

    def _already_done(self, entry: ArchiveEntry, final: Path, expected: str | None,
                      source: str) -> dict | None:
        """Report row for a finished archive that needs no download, or None."""
        if not final.exists():
            return None
        stat = final.stat()
        prev = self.previous.get(entry.name, {})
        # Same file as verified by the last successful run (size, mtime, hash): skip re-hashing.
        if (prev.get("bytes") == stat.st_size and prev.get("mtime_ns") == stat.st_mtime_ns
                and prev.get("sha256") and expected in (None, prev["sha256"])
                and (entry.size is None or entry.size == stat.st_size)):
            return {**prev, "attempts": 0, "resumed": False, "seconds": 0.0, "skipped": True}
        # e.g. an archive the user downloaded in a browser and put here: one read for both checks
        hasher = hashlib.sha256()
        zipcheck = ZipStreamCheck() if entry.name.lower().endswith(".zip") else None
        scan_file(final, hasher=hasher, zipcheck=zipcheck)
        sha = hasher.hexdigest()
        try:
            check_archive(final, name=entry.name, size=entry.size, sha256=sha, expected_sha=expected,
                          sha_source=source, zipcheck=zipcheck)
        except _Integrity as exc:
            log.warning("%s: existing %s fails verification (%s); downloading it again",
                        entry.name, final, exc)
            return None
        return {"bytes": stat.st_size, "sha256": sha, "mtime_ns": stat.st_mtime_ns, "attempts": 0,
                "resumed": False, "seconds": 0.0, "skipped": True}

    def run_one(self, entry: ArchiveEntry) -> dict:
        start = time.perf_counter()
        final = self.out_dir / entry.name
        expected, source = self._expected(entry)
        done = self._already_done(entry, final, expected, source)
        if done is not None:
            self.record.record(entry.name, done["sha256"])
            return done
        url = resolve_url(entry, self.base_url)
        part = self.out_dir / PARTIAL_DIR / (entry.name + ".part")
        fetcher = _Fetcher(entry=entry, url=url, part=part, options=self.options, bar=self.bar,
                           out_dir=self.out_dir)
        for round_ in (1, 2):
            fetcher.fetch()
            sha = fetcher.hasher.hexdigest()
            try:
                if fetcher.total is not None and part.stat().st_size != fetcher.total:
                    raise _Integrity(f"{part.stat().st_size} bytes on disk, "
                                     f"the source announced {fetcher.total}")
                check_archive(part, name=entry.name, size=entry.size, sha256=sha, expected_sha=expected,
                              sha_source=source, zipcheck=fetcher.zipcheck)
                break
            except _Integrity as exc:
                if _looks_like_html(part.read_bytes()[:64]):
                    raise fetcher._html_error() from None
                if round_ == 2:
                    fetcher.restart()
                    raise DownloadError(f"{entry.name}: {exc} (also after re-fetching from scratch) "
                                        f"from {url}") from None
                log.warning("%s: %s; re-fetching from scratch", entry.name, exc)
                fetcher.restart()
        os.replace(part, final)  # the final name appears only after every check passed
        self.record.record(entry.name, sha)
        return {"bytes": final.stat().st_size, "sha256": sha, "mtime_ns": final.stat().st_mtime_ns,
                "attempts": fetcher.attempts, "resumed": fetcher.resumed,
                "seconds": round(time.perf_counter() - start, 3), "skipped": False, "url": url}


def folder_lock(out_dir: Path):
    """Hold an flock on ``out_dir/.lock`` for the block; a second download into the folder waits.

    Without it two downloads into one folder would write the same ``.partial/<name>.part`` and one would
    rename it while the other was still appending (a corrupt archive under its final name). A second run
    waits here, then finds the first run's archives verified. The kernel drops the flock when the
    holder dies, so a killed run never leaves the folder locked.
    """
    return exclusive_lock(out_dir / LOCK_NAME, what="mmsf download")


def download_archives(*, entries: list[ArchiveEntry], out_dir: str | Path, base_url: str | None = None,
                      options: DownloadOptions = DownloadOptions()) -> dict:
    """Download (or verify already present) ``entries`` into ``out_dir``; return the report.

    All archives are attempted even when some fail; then a DownloadError lists every failure and
    no report is written (the report is the stage's "done" file).
    """
    out_dir = Path(out_dir)
    if base_url:  # a url that leaves --base-url fails before anything is fetched
        for entry in entries:
            resolve_url(entry, base_url)
    out_dir.mkdir(parents=True, exist_ok=True)
    with folder_lock(out_dir):
        return _download_locked(entries=entries, out_dir=out_dir, base_url=base_url, options=options)


def _download_locked(*, entries: list[ArchiveEntry], out_dir: Path, base_url: str | None,
                     options: DownloadOptions) -> dict:
    known = [e.size for e in entries]
    total = sum(known) if all(s is not None for s in known) else None
    start = time.perf_counter()
    with tqdm(total=total, unit="B", unit_scale=True, unit_divisor=1024, desc="download",
              disable=not options.progress) as bar:
        downloader = _Downloader(out_dir=out_dir, base_url=base_url, options=options, bar=bar)
        with ThreadPoolExecutor(max_workers=max(1, options.jobs)) as pool:
            futures = {e.name: pool.submit(downloader.run_one, e) for e in entries}
        results, failures = {}, []
        for name, future in futures.items():
            try:
                results[name] = future.result()
            except (DownloadError, OSError, ValueError) as exc:
                failures.append(str(exc))
    if failures:
        raise DownloadError(f"{len(failures)} of {len(entries)} archives failed:\n  " + "\n  ".join(failures))
    archives = {**downloader.previous, **results}
    report = {"archives": {k: archives[k] for k in sorted(archives)},
              "total_bytes": sum(r["bytes"] for r in results.values()),
              "seconds": round(time.perf_counter() - start, 3)}
    atomic_write_json(out_dir / REPORT_NAME, report)
    return report
