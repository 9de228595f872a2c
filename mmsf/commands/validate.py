"""``mmsf validate``: check every drive a split needs; write a JSON report of all problems."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--root", required=True, type=Path, help="root of the extracted KITTI raw tree")
    parser.add_argument("--drives", action="append", type=Path, default=[], metavar="LIST.txt",
                        help="drive list (one name per line); may be repeated")
    parser.add_argument("--split", action="append", type=Path, default=[], metavar="SPLIT.json",
                        help="split JSON of the split stage (its 'train' and 'val' drives); may be repeated")
    parser.add_argument("--report", required=True, type=Path, help="JSON report to write (also on failure)")
    parser.add_argument("--jobs", type=int, default=None, help="decoding threads (default: CPU count, max 8)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from mmsf.data.acquire.validate import read_drive_list, read_split_drives, summarize, validate_drives
    from mmsf.utils.io import atomic_write_json

    if not args.drives and not args.split:
        raise ValueError("give at least one --drives LIST.txt or --split SPLIT.json")
    drives = [n for path in args.drives for n in read_drive_list(path)]
    drives += [n for path in args.split for n in read_split_drives(path)]
    if not drives:
        raise ValueError(f"no drives listed in {', '.join(map(str, args.drives + args.split))}")
    report = validate_drives(root=args.root, drives=drives, jobs=args.jobs, progress=not args.no_progress)
    atomic_write_json(args.report, report)  # written even when broken, so that users can read it
    print(summarize(report))
    print(f"report: {args.report}")
    return 0 if report["ok"] else 1
