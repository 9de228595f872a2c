"""``mmsf download``: fetch the archives of a manifest with resume, retries and integrity checks."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--manifest", required=True, type=Path,
                        help="archive manifest TSV (name, url, size, sha256)")
    parser.add_argument("--out", required=True, type=Path, help="download folder")
    parser.add_argument("--base-url", default=None,
                        help="base for relative manifest urls: http(s)://, file:// or a local mirror folder")
    parser.add_argument("--jobs", type=int, default=4, help="archives downloaded at once (default 4)")
    parser.add_argument("--only", nargs="+", metavar="NAME", default=None,
                        help="download only these archives (manifest names)")
    parser.add_argument("--retries", type=int, default=5,
                        help="retries per archive on transient failures (default 5)")
    parser.add_argument("--timeout", type=float, default=60.0, help="socket timeout in seconds (default 60)")
    parser.add_argument("--backoff", type=float, default=1.0,
                        help="first retry delay in seconds, doubled per retry (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from mmsf.data.acquire.download import DownloadOptions, download_archives
    from mmsf.data.acquire.manifest import read_manifest, select_entries

    if args.jobs < 1 or args.retries < 0 or args.timeout <= 0 or args.backoff < 0:
        raise ValueError("--jobs must be >= 1, --retries >= 0, --timeout > 0, --backoff >= 0")
    entries = select_entries(read_manifest(args.manifest), args.only)
    options = DownloadOptions(jobs=args.jobs, retries=args.retries, timeout=args.timeout,
                              backoff=args.backoff, progress=not args.no_progress)
    report = download_archives(entries=entries, out_dir=args.out, base_url=args.base_url, options=options)
    done = [report["archives"][e.name] for e in entries]
    fetched = sum(1 for r in done if not r["skipped"])
    print(f"download: {len(done)} archives ok in {args.out} ({fetched} fetched, "
          f"{len(done) - fetched} already verified, {report['total_bytes'] / 1e6:.1f} MB)")
    return 0
