"""``mmsf extract``: unpack verified archives into a KITTI raw tree (zip-slip safe, idempotent)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--archives", required=True, type=Path, help="folder holding the downloaded zips")
    parser.add_argument("--out", required=True, type=Path, help="root of the extracted KITTI raw tree")
    parser.add_argument("--manifest", type=Path, default=None,
                        help="archive manifest TSV: extract exactly its archives (and check their sha256 "
                             "where it has one); default: every *.zip in --archives")
    parser.add_argument("--only", nargs="+", metavar="NAME", default=None,
                        help="with --manifest: extract only these archives of it")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from mmsf.data.acquire.extract import MARKER_DIR, REPORT_NAME, extract_archives
    from mmsf.data.acquire.manifest import read_manifest, select_entries

    names, expected = None, None
    if args.only and args.manifest is None:
        raise ValueError("--only needs --manifest (the archives are named there)")
    if args.manifest is not None:
        entries = select_entries(read_manifest(args.manifest), args.only)
        names = [e.name for e in entries]
        expected = {e.name: e.sha256 for e in entries if e.sha256}
    report = extract_archives(archives_dir=args.archives, out_root=args.out, names=names,
                              expected_sha256=expected, progress=not args.no_progress)
    rows = report["archives"].values()
    done = sum(1 for r in rows if not r["skipped"])
    repaired = sum(1 for r in rows if r["skipped"] and r["repaired"])
    fixed = f", {repaired} repaired ({sum(r['repaired'] for r in rows)} files restored)" if repaired else ""
    print(f"extract: {len(rows)} archives in {args.out} ({done} extracted{fixed}, "
          f"{len(rows) - done - repaired} already there); report {args.out / MARKER_DIR / REPORT_NAME}")
    return 0
