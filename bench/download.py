"""Download throughput: mmsf's downloader vs a plain single-stream copy from the same loopback server.

    .venv/bin/python bench/download.py [--mb 200] [--repeats 3]

Serves a generated zip (stored random members, ~``--mb`` MB) from tests/loopback_server.py on
127.0.0.1 and times, alternately on the same server:

* plain: ``shutil.copyfileobj(urlopen(url), f)``;
* mmsf:  ``download_archives`` — the same transfer plus inline sha256, the zip CRC test of every
  member (a second pass over the file) and the final rename.

Two server settings: unpaced loopback (CPU-bound: on a 2-core machine the loopback copy runs at
~1.4 GB/s, faster than sha256 itself, ~1.1 GB/s, so integrity work shows) and paced to ``--rate``
MB/s like a fast network link (KITTI's S3 mirror delivers far less), where the checks overlap the
transfer. Prints MB/s of each (median of the repeats) and the ratio mmsf / plain (target >= 0.8).
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import os
import shutil
import statistics
import tempfile
import time
import urllib.request
import zipfile
from pathlib import Path

from mmsf.data.download import DownloadOptions, download_archives
from mmsf.data.manifest import ArchiveEntry


def load_loopback_server():
    # The server lives with the tests; load it by file path (no sys.path edits).
    path = Path(__file__).resolve().parents[1] / "tests" / "loopback_server.py"
    spec = importlib.util.spec_from_file_location("loopback_server", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_archive(megabytes: int) -> bytes:
    member = 8 << 20
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for i in range(max(1, (megabytes << 20) // member)):
            zf.writestr(f"data/{i:06d}.bin", os.urandom(member))
    return buf.getvalue()


def time_plain(url: str, dst: Path) -> float:
    start = time.perf_counter()
    with urllib.request.urlopen(url) as response, open(dst, "wb") as fh:
        shutil.copyfileobj(response, fh)
    seconds = time.perf_counter() - start
    dst.unlink()
    return seconds


def time_mmsf(entry: ArchiveEntry, base_url: str, out_dir: Path) -> float:
    start = time.perf_counter()
    download_archives(entries=[entry], out_dir=out_dir, base_url=base_url,
                      options=DownloadOptions(jobs=1, progress=False))
    seconds = time.perf_counter() - start
    shutil.rmtree(out_dir)
    return seconds


def measure(server_module, data: bytes, *, rate: float | None, repeats: int) -> tuple[float, float]:
    """Median seconds (plain, mmsf) for one server setting."""
    entry = ArchiveEntry(name="bench.zip", url="bench.zip", size=len(data), sha256=None, source="bench")
    plain, ours = [], []
    with server_module.LoopbackServer(rate_bytes_per_s=rate) as server, tempfile.TemporaryDirectory() as tmp:
        server.add("bench.zip", data)
        tmp = Path(tmp)
        time_plain(server.url("bench.zip"), tmp / "warmup.zip")
        for i in range(repeats):  # alternate so that machine load hits both alike
            plain.append(time_plain(server.url("bench.zip"), tmp / "plain.zip"))
            ours.append(time_mmsf(entry, server.base_url, tmp / f"mmsf{i}"))
    return statistics.median(plain), statistics.median(ours)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mb", type=int, default=200, help="archive size in MiB (default 200)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each (default 3)")
    parser.add_argument("--rate", type=float, default=200.0,
                        help="paced server speed in MB/s for the second setting (default 200; 0 skips it)")
    args = parser.parse_args()

    data = make_archive(args.mb)
    size_mb = len(data) / 1e6
    server_module = load_loopback_server()
    print(f"archive: {size_mb:.1f} MB zip, {args.repeats} runs each (median); mmsf includes inline sha256, "
          f"the zip CRC test and the rename")
    settings = [("loopback, unpaced", None)]
    if args.rate:
        settings.append((f"paced {args.rate:g} MB/s", args.rate * 1e6))
    for label, rate in settings:
        plain_s, ours_s = measure(server_module, data, rate=rate, repeats=args.repeats)
        plain_mbs, ours_mbs = size_mb / plain_s, size_mb / ours_s
        print(f"{label:>20}: plain copyfileobj(urlopen) {plain_mbs:7.1f} MB/s | mmsf {ours_mbs:7.1f} MB/s | "
              f"ratio {ours_mbs / plain_mbs:.2f} (target >= 0.8)")


if __name__ == "__main__":
    main()
