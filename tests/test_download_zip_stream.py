"""Inline zip CRC test (mmsf.data.acquire.zip_stream) on its own and inside the download stage."""

from __future__ import annotations

import hashlib
import io
import os
import zipfile

import pytest

from mmsf.data.acquire.download import DownloadError, DownloadOptions, download_archives
from mmsf.data.acquire.manifest import ArchiveEntry
from mmsf.data.acquire.zip_stream import ZipCorrupt, ZipStreamCheck
from mmsf.synth.loopback import LoopbackServer

# Stalled requests never answer before the client gives up, so this only needs to exceed what a
# healthy loopback request can take on a loaded machine (each stall fault costs this much).
STALL_TIMEOUT = 2.0
FAST = DownloadOptions(jobs=1, retries=3, timeout=STALL_TIMEOUT, backoff=0.01, progress=False)
MEMBERS = [("a/noise.bin", os.urandom(50_000)), ("b/empty.txt", b""), ("c/text.txt", b"scene flow " * 9000),
           ("d/\u00e9t\u00e9.txt", b"utf-8 name"), ("e/dir/", b"")]


class _Unseekable(io.RawIOBase):
    """A write-only stream: zipfile must then defer sizes and CRCs to data descriptors."""

    def __init__(self):
        self.data = bytearray()

    def writable(self):
        return True

    def write(self, b):
        self.data += b
        return len(b)


def make_zip(method: int, *, descriptors: bool = False, zip64: bool = False) -> bytes:
    out = _Unseekable() if descriptors else io.BytesIO()
    with zipfile.ZipFile(out, "w", method) as zf:
        for name, data in MEMBERS:
            with zf.open(name, "w", force_zip64=zip64) as fh:
                fh.write(data)
    return bytes(out.data) if descriptors else out.getvalue()


def member_data_offset(blob: bytes, name: str) -> int:
    """Offset in ``blob`` of the middle of ``name``'s (compressed) data."""
    info = zipfile.ZipFile(io.BytesIO(blob)).getinfo(name)
    at = info.header_offset
    name_len, extra_len = (int.from_bytes(blob[at + i:at + i + 2], "little") for i in (26, 28))
    return at + 30 + name_len + extra_len + info.compress_size // 2


def flipped(blob: bytes, pos: int) -> bytes:
    b = bytearray(blob)
    b[pos] ^= 0x01
    return bytes(b)


def check(blob: bytes, tmp_path, chunk: int) -> bool:
    zc = ZipStreamCheck()
    for i in range(0, len(blob), chunk):
        zc.feed(blob[i:i + chunk])
    path = tmp_path / "x.zip"
    path.write_bytes(blob)
    return zc.finish(path)


@pytest.mark.parametrize("kind", ["stored", "deflated", "descriptors", "zip64", "zip64_descriptors"])
@pytest.mark.parametrize("chunk", [1, 4093, 1 << 20])
def test_valid_zips_pass_inline(tmp_path, kind, chunk):
    method = zipfile.ZIP_STORED if kind == "stored" else zipfile.ZIP_DEFLATED
    blob = make_zip(method, descriptors="descriptors" in kind, zip64="zip64" in kind)
    if "descriptors" in kind:
        assert all(i.flag_bits & 0x8 for i in zipfile.ZipFile(io.BytesIO(blob)).infolist())
    assert check(blob, tmp_path, chunk) is True  # conclusive: no testzip needed


@pytest.mark.parametrize("method,descriptors", [(zipfile.ZIP_STORED, False), (zipfile.ZIP_DEFLATED, False),
                                                (zipfile.ZIP_DEFLATED, True)])
@pytest.mark.parametrize("member", ["a/noise.bin", "c/text.txt"])
def test_flipped_member_byte_names_the_member(tmp_path, method, descriptors, member):
    blob = make_zip(method, descriptors=descriptors)
    with pytest.raises(ZipCorrupt, match=f"CRC error in zip member '{member}'"):
        check(flipped(blob, member_data_offset(blob, member)), tmp_path, 4093)


def test_central_directory_must_agree(tmp_path):
    blob = make_zip(zipfile.ZIP_DEFLATED)
    info = zipfile.ZipFile(io.BytesIO(blob)).getinfo("c/text.txt")
    zf = zipfile.ZipFile(io.BytesIO(blob))
    # The CRC field (offset 16) of c/text.txt's central entry; its local header and data stay intact.
    central = blob.index(b"PK\x01\x02" + blob[zf.start_dir + 4:zf.start_dir + 6], zf.start_dir)
    while int.from_bytes(blob[central + 42:central + 46], "little") != info.header_offset:
        central = blob.index(b"PK\x01\x02", central + 4)
    with pytest.raises(ZipCorrupt, match=r"'c/text.txt': central directory CRC"):
        check(flipped(blob, central + 16), tmp_path, 4093)


def test_unfollowable_zip_is_inconclusive(tmp_path):
    blob = make_zip(zipfile.ZIP_STORED, descriptors=True)  # where stored data ends: only the directory says
    assert check(blob, tmp_path, 4093) is False
    assert check(b"prefix" + make_zip(zipfile.ZIP_STORED), tmp_path, 4093) is False


@pytest.fixture
def server():
    with LoopbackServer() as s:
        yield s


@pytest.fixture
def no_testzip(monkeypatch):
    """Fail loudly if the full second pass runs: the inline check must have done the work."""
    def forbidden(self):
        raise AssertionError("testzip ran")
    monkeypatch.setattr(zipfile.ZipFile, "testzip", forbidden)


def entry(name, *, size=None, sha256=None):
    return ArchiveEntry(name=name, url=name, size=size, sha256=sha256, source=f"test:{name}")


@pytest.mark.parametrize("method,descriptors", [(zipfile.ZIP_STORED, False), (zipfile.ZIP_DEFLATED, False),
                                                (zipfile.ZIP_DEFLATED, True)])
def test_download_checks_inline(server, tmp_path, no_testzip, method, descriptors):
    good = make_zip(method, descriptors=descriptors)
    server.add("good.zip", good)
    server.add("bad.zip", flipped(good, member_data_offset(good, "c/text.txt")))
    with pytest.raises(DownloadError, match=r"bad\.zip: CRC error in zip member 'c/text.txt'.*re-fetching"):
        download_archives(entries=[entry("good.zip"), entry("bad.zip")], out_dir=tmp_path,
                          base_url=server.base_url, options=FAST)
    assert (tmp_path / "good.zip").read_bytes() == good
    assert not (tmp_path / "bad.zip").exists() and not (tmp_path / ".partial" / "bad.zip.part").exists()


def test_resumed_download_is_fully_crc_checked(server, tmp_path, no_testzip):
    """A partial left by an earlier run with a corrupt byte: the re-scan from disk catches it."""
    good = make_zip(zipfile.ZIP_DEFLATED)
    cut = member_data_offset(good, "c/text.txt") + 10
    (tmp_path / ".partial").mkdir()
    earlier = flipped(good[:cut], member_data_offset(good, "a/noise.bin"))
    (tmp_path / ".partial" / "a.zip.part").write_bytes(earlier)
    server.add("a.zip", good)
    # No sha256 known: only the CRC test can tell the resumed file is bad.
    report = download_archives(entries=[entry("a.zip")], out_dir=tmp_path, base_url=server.base_url,
                               options=FAST)
    assert (tmp_path / "a.zip").read_bytes() == good
    requests = server.requests_for("a.zip")
    assert requests[0][1] == f"bytes={cut}-" and requests[-1][1] is None  # resumed, then re-fetched whole
    assert report["archives"]["a.zip"]["sha256"] == hashlib.sha256(good).hexdigest()


def test_unfollowable_zip_falls_back_to_testzip(server, tmp_path, monkeypatch):
    blob = make_zip(zipfile.ZIP_STORED, descriptors=True)
    calls = []
    real = zipfile.ZipFile.testzip
    monkeypatch.setattr(zipfile.ZipFile, "testzip", lambda self: calls.append(1) or real(self))
    server.add("a.zip", flipped(blob, member_data_offset(blob, "a/noise.bin")), faults=[])
    with pytest.raises(DownloadError, match=r"a\.zip: CRC error in zip member 'a/noise.bin'"):
        download_archives(entries=[entry("a.zip")], out_dir=tmp_path, base_url=server.base_url, options=FAST)
    assert len(calls) == 2  # both fetches were CRC-tested by the full pass
    server.add("b.zip", blob)
    download_archives(entries=[entry("b.zip")], out_dir=tmp_path, base_url=server.base_url, options=FAST)
    assert (tmp_path / "b.zip").read_bytes() == blob
