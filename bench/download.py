"""Download throughput: mmsf's downloader vs a plain single-stream copy from the same loopback server.

    .venv/bin/python bench/download.py [--mb 128] [--repeats 3] [--rates 100,200,400,800]

Serves a generated zip (stored random members, ~``--mb`` MiB) from mmsf.synth.loopback on
127.0.0.1 and times, alternately on the same server (so machine load hits both alike):

* plain: ``shutil.copyfileobj(urlopen(url), f)``;
* mmsf:  ``download_archives`` -- the same transfer plus inline sha256, the inline CRC-32 test of
  every zip member with the central-directory cross-check, and the final rename.

Rows: the server paced to each of ``--rates`` MB/s (a network link; KITTI's S3 mirror delivers far
less) and unpaced loopback. Unpaced, on a small machine that also runs the server, the plain copy
can outrun sha256 itself, so that row also prints the *bound*: no downloader that must sha256 every
byte can beat the in-memory sha256 rate of the same archive (measured in this run), i.e. a ratio of
at most sha256 / plain. Each row: MB/s of plain and mmsf (median of the repeats), ratio (target 0.8).
"""

from __future__ import annotations

import argparse
import hashlib
import io
import os
import shutil
import statistics
import tempfile
import time
import urllib.request
import zipfile
from pathlib import Path

from mmsf.data.acquire.download import DownloadOptions, download_archives
from mmsf.data.acquire.manifest import ArchiveEntry
from mmsf.synth import loopback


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


def sha256_rate(data: bytes, repeats: int) -> float:
    """MB/s of hashlib.sha256 over the archive in memory (the ceiling of any verifying downloader)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        hashlib.sha256(data).digest()
        times.append(time.perf_counter() - start)
    return len(data) / 1e6 / statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mb", type=int, default=128, help="archive size in MiB (default 128)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each (default 3)")
    parser.add_argument("--rates", default="100,200,400,800",
                        help="paced server speeds in MB/s, comma-separated ('' for none)")
    args = parser.parse_args()

    data = make_archive(args.mb)
    size_mb = len(data) / 1e6
    print(f"archive: {size_mb:.1f} MB zip, {args.repeats} runs each (median, alternating); mmsf includes "
          f"inline sha256, the inline zip CRC test and the rename")
    settings = [(f"paced {float(r):g} MB/s", float(r) * 1e6) for r in args.rates.split(",") if r.strip()]
    settings.append(("unpaced loopback", None))
    for label, rate in settings:
        plain_s, ours_s = measure(loopback, data, rate=rate, repeats=args.repeats)
        plain_mbs, ours_mbs = size_mb / plain_s, size_mb / ours_s
        print(f"{label:>18}: plain {plain_mbs:7.1f} MB/s | mmsf {ours_mbs:7.1f} MB/s | "
              f"ratio {ours_mbs / plain_mbs:.2f} (target >= 0.8)")
        if rate is None:
            sha_mbs = sha256_rate(data, repeats=max(3, args.repeats))
            print(f"{'bound':>18}: in-memory sha256 {sha_mbs:7.1f} MB/s on this machine -> no downloader "
                  f"that hashes every byte exceeds ratio {min(1.0, sha_mbs / plain_mbs):.2f} here "
                  f"(mmsf reaches {ours_mbs / sha_mbs:.2f} of that ceiling)")


if __name__ == "__main__":
    main()
