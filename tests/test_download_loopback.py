"""Download stage against a real HTTP server on 127.0.0.1 that injects faults."""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import zipfile

import cv2
import numpy as np
import pytest

from mmsf.commands import download as download_cmd
from mmsf.data.acquire.download import DownloadError, DownloadOptions, download_archives
from mmsf.data.acquire.manifest import ArchiveEntry
from mmsf.synth.loopback import LoopbackServer

# Stalled requests never answer before the client gives up, so this only needs to exceed what a
# healthy loopback request can take on a loaded machine (each stall fault costs this much).
STALL_TIMEOUT = 2.0
FAST = DownloadOptions(jobs=4, retries=3, timeout=STALL_TIMEOUT, backoff=0.01, progress=False)


def make_zip(seed: int, frames: int = 3) -> bytes:
    """A small KITTI-like drive zip of noise PNGs (stored, so a flipped byte hits member data)."""
    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for i in range(frames):
            img = rng.integers(0, 256, size=(32, 96, 3), dtype=np.uint8)
            ok, png = cv2.imencode(".png", img)
            assert ok
            member = f"2011_09_26/2011_09_26_drive_{seed:04d}_sync/image_02/data/{i:010d}.png"
            zf.writestr(member, png.tobytes())
    return buf.getvalue()


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def entry(name: str, url: str | None = None, *, size=None, sha256=None) -> ArchiveEntry:
    return ArchiveEntry(name=name, url=url or name, size=size, sha256=sha256, source=f"test:{name}")


@pytest.fixture
def server():
    with LoopbackServer() as s:
        yield s


def test_parallel_download_then_skip(server, tmp_path):
    data = {f"d{i}.zip": make_zip(i) for i in range(3)}
    for name, blob in data.items():
        server.add(name, blob)
    report = download_archives(entries=[entry(n) for n in data], out_dir=tmp_path, base_url=server.base_url,
                               options=FAST)
    for name, blob in data.items():
        assert (tmp_path / name).read_bytes() == blob
        assert report["archives"][name]["sha256"] == sha(blob)
        assert report["archives"][name]["attempts"] == 1
    assert sorted(p.name for p in (tmp_path / ".partial").iterdir()) == []
    recorded = dict(line.split("\t") for line in (tmp_path / "sha256.tsv").read_text().splitlines())
    assert recorded == {n: sha(b) for n, b in data.items()}
    assert json.loads((tmp_path / "download_report.json").read_text()) == report
    # Re-run: everything is already verified, the server is not asked again.
    before = len(server.requests)
    again = download_archives(entries=[entry(n) for n in data], out_dir=tmp_path, base_url=server.base_url,
                              options=FAST)
    assert len(server.requests) == before
    assert all(r["skipped"] for r in again["archives"].values())


@pytest.mark.parametrize("faults,resumed", [
    (["cut"], True), (["truncate"], True), (["500", "500"], False), (["stall"], False),
    (["stall_body"], True), (["cut", "norange"], False), (["flip"], False), (["truncate", "flip"], True),
])
def test_faults_recover(server, tmp_path, faults, resumed):
    blob = make_zip(7, frames=4)
    server.add("a.zip", blob, faults=faults)
    report = download_archives(entries=[entry("a.zip")], out_dir=tmp_path, base_url=server.base_url,
                               options=FAST)
    assert (tmp_path / "a.zip").read_bytes() == blob
    row = report["archives"]["a.zip"]
    assert row["sha256"] == sha(blob)
    assert row["resumed"] is resumed
    requests = server.requests_for("a.zip")
    assert row["attempts"] == len(requests) == len([f for f in faults if f != "norange"]) + 1
    if resumed:  # the retry asked only for the missing bytes
        assert any(r[1] and r[1] != "bytes=0-" for r in requests[1:])
    if "flip" in faults:  # a CRC failure re-fetches from scratch, without Range
        assert requests[-1][1] is None
    assert not (tmp_path / ".partial" / "a.zip.part").exists()


@pytest.mark.parametrize("kept", ["prefix", "complete", "too_long"])
def test_resume_partial_from_earlier_run(server, tmp_path, kept):
    blob = make_zip(3, frames=4)
    partial = {"prefix": blob[:1000], "complete": blob, "too_long": blob + b"stale"}[kept]
    server.add("a.zip", blob)
    (tmp_path / ".partial").mkdir()
    (tmp_path / ".partial" / "a.zip.part").write_bytes(partial)
    report = download_archives(entries=[entry("a.zip", size=len(blob), sha256=sha(blob))], out_dir=tmp_path,
                               base_url=server.base_url, options=FAST)
    assert server.requests_for("a.zip")[0][1] == f"bytes={len(partial)}-"
    assert (tmp_path / "a.zip").read_bytes() == blob
    # "complete" is answered 416 bytes */N and needs no body; "too_long" (416 too) starts over.
    assert len(server.requests_for("a.zip")) == (2 if kept == "too_long" else 1)
    assert report["archives"]["a.zip"]["resumed"] is (kept == "prefix")


def test_permanently_corrupt_archive_fails_naming_it(server, tmp_path):
    good, bad = make_zip(1), bytearray(make_zip(2))
    bad[len(bad) // 2] ^= 0xFF  # inside a stored PNG member: the zip's CRC no longer matches
    server.add("good.zip", good)
    server.add("bad.zip", bytes(bad))
    with pytest.raises(DownloadError, match=r"bad\.zip: CRC error in zip member .*re-fetching from scratch"):
        download_archives(entries=[entry("good.zip"), entry("bad.zip")], out_dir=tmp_path,
                          base_url=server.base_url, options=FAST)
    assert (tmp_path / "good.zip").read_bytes() == good  # the healthy one still finished
    assert not (tmp_path / "bad.zip").exists()
    assert not (tmp_path / ".partial" / "bad.zip.part").exists()
    assert not (tmp_path / "download_report.json").exists()
    assert len(server.requests_for("bad.zip")) == 2


def test_recorded_sha_is_enforced(server, tmp_path):
    first, changed = make_zip(4), make_zip(5)
    server.add("a.zip", first)
    download_archives(entries=[entry("a.zip")], out_dir=tmp_path, base_url=server.base_url, options=FAST)
    (tmp_path / "a.zip").unlink()
    server.add("a.zip", changed)  # silently updated upstream: a valid zip with other bytes
    with pytest.raises(DownloadError, match=r"a\.zip: sha256 .* differs from .*/sha256\.tsv"):
        download_archives(entries=[entry("a.zip")], out_dir=tmp_path, base_url=server.base_url, options=FAST)
    assert not (tmp_path / "a.zip").exists()


def test_manifest_sha_and_size_are_enforced(server, tmp_path):
    blob = make_zip(6)
    server.add("a.zip", blob, faults=["flip"])
    report = download_archives(entries=[entry("a.zip", size=len(blob), sha256=sha(blob))], out_dir=tmp_path,
                               base_url=server.base_url, options=FAST)
    assert report["archives"]["a.zip"]["attempts"] == 2
    server.add("b.zip", blob)
    with pytest.raises(DownloadError, match=r"b\.zip: size .* manifest says 5"):
        download_archives(entries=[entry("b.zip", size=5)], out_dir=tmp_path, base_url=server.base_url,
                          options=FAST)


@pytest.mark.parametrize("fault", ["html", "html_octet"])
def test_html_login_page(server, tmp_path, fault):
    server.add("a.zip", make_zip(1), faults=[fault] * 5)
    with pytest.raises(DownloadError) as info:
        download_archives(entries=[entry("a.zip")], out_dir=tmp_path, base_url=server.base_url, options=FAST)
    message = str(info.value)
    assert "a.zip" in message and "HTML page" in message and "login" in message
    assert "--base-url" in message and str(tmp_path) in message
    assert not (tmp_path / "a.zip").exists() and not (tmp_path / ".partial" / "a.zip.part").exists()


def test_retries_exhausted_and_404(server, tmp_path):
    server.add("a.zip", make_zip(1), faults=["500"] * 10)
    with pytest.raises(DownloadError, match=r"a\.zip: giving up after 4 attempts.*HTTP 500"):
        download_archives(entries=[entry("a.zip")], out_dir=tmp_path, base_url=server.base_url, options=FAST)
    with pytest.raises(DownloadError, match=r"missing\.zip: HTTP 404"):
        download_archives(entries=[entry("missing.zip")], out_dir=tmp_path, base_url=server.base_url,
                          options=FAST)
    assert len(server.requests_for("missing.zip")) == 1  # a 404 is not retried


def test_file_url_and_local_mirror(tmp_path):
    mirror = tmp_path / "mirror" / "raw_data"
    mirror.mkdir(parents=True)
    blobs = {f"m{i}.zip": make_zip(10 + i) for i in range(2)}
    for name, blob in blobs.items():
        (mirror / name).write_bytes(blob)
    for i, base in enumerate([str(mirror), mirror.as_uri()]):
        out = tmp_path / f"out{i}"
        download_archives(entries=[entry(n) for n in blobs], out_dir=out, base_url=base, options=FAST)
        assert all((out / n).read_bytes() == b for n, b in blobs.items())
    out = tmp_path / "abs"
    download_archives(entries=[entry("m0.zip", (mirror / "m0.zip").as_uri())], out_dir=out, options=FAST)
    assert (out / "m0.zip").read_bytes() == blobs["m0.zip"]
    # An https manifest (the real KITTI one) with a local mirror: the mirror is used, by name.
    out = tmp_path / "mirrored"
    kitti = entry("m1.zip", "https://s3.eu-central-1.amazonaws.com/avg-kitti/raw_data/x/m1.zip")
    download_archives(entries=[kitti], out_dir=out, base_url=str(mirror), options=FAST)
    assert (out / "m1.zip").read_bytes() == blobs["m1.zip"]


def test_user_placed_archive_is_verified(server, tmp_path):
    blob = make_zip(8)
    server.add("a.zip", blob)
    (tmp_path / "a.zip").write_bytes(blob)  # downloaded in a browser
    report = download_archives(entries=[entry("a.zip")], out_dir=tmp_path, base_url=server.base_url,
                               options=FAST)
    assert report["archives"]["a.zip"]["skipped"] and not server.requests
    (tmp_path / "b.zip").write_bytes(b"<!DOCTYPE html><html>saved login page</html>")
    server.add("b.zip", blob)
    download_archives(entries=[entry("b.zip")], out_dir=tmp_path, base_url=server.base_url, options=FAST)
    assert (tmp_path / "b.zip").read_bytes() == blob


def run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    download_cmd.add_arguments(parser)
    return download_cmd.run(parser.parse_args(argv))


def test_cli(server, tmp_path, capsys):
    blobs = {"x.zip": make_zip(20), "y.zip": make_zip(21)}
    for name, blob in blobs.items():
        server.add(name, blob, faults=["cut"])
    manifest = tmp_path / "archives.tsv"
    manifest.write_text("name\turl\tsize\tsha256\n" + "".join(
        f"{n}\tdir/../{n}\t{len(b)}\t{sha(b)}\n" for n, b in blobs.items()))
    out = tmp_path / "dl"
    argv = ["--manifest", str(manifest), "--out", str(out), "--base-url", server.base_url,
            "--timeout", str(STALL_TIMEOUT), "--backoff", "0.01", "--no-progress"]
    assert run_cli(argv + ["--only", "y.zip"]) == 0
    assert (out / "y.zip").exists() and not (out / "x.zip").exists()
    assert run_cli(argv + ["--jobs", "2"]) == 0
    assert "2 archives ok" in capsys.readouterr().out
    assert sorted(json.loads((out / "download_report.json").read_text())["archives"]) == ["x.zip", "y.zip"]
    with pytest.raises(ValueError, match="--only names not in the manifest: z.zip"):
        run_cli(argv + ["--only", "z.zip"])
