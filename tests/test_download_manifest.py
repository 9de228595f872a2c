"""Archive manifest TSV: parsing, errors with file and line, URL resolution."""

from __future__ import annotations

from pathlib import Path

import pytest

from mmsf.data.acquire.manifest import file_url_path as local_path
from mmsf.data.acquire.manifest import read_manifest, resolve_url, select_entries

HEADER = "name\turl\tsize\tsha256\n"
SHA = "ab" * 32


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "archives.tsv"
    path.write_text(text)
    return path


def test_read_manifest(tmp_path):
    path = write(tmp_path, "# KITTI raw\n" + HEADER + f"a.zip\thttps://h/x/a.zip\t12\t{SHA.upper()}\n\n"
                 "b.zip\tdrive/b.zip\t\t\n")
    a, b = read_manifest(path)
    assert (a.name, a.url, a.size, a.sha256) == ("a.zip", "https://h/x/a.zip", 12, SHA)
    assert (b.size, b.sha256) == (None, None)
    assert b.source == f"{path}:5"


@pytest.mark.parametrize("row,message", [
    ("a.zip\thttp://h/a.zip\t12", "expected 4 tab-separated fields"),
    ("a.zip\thttp://h/a.zip\tbig\t", "size 'big' of 'a.zip' is not a non-negative integer"),
    ("a.zip\thttp://h/a.zip\t1\tdeadbeef", "sha256 'deadbeef' of 'a.zip' is not 64 hex digits"),
    ("../a.zip\thttp://h/a.zip\t1\t", "bad archive name '../a.zip'"),
    ("a.zip\tftp://h/a.zip\t1\t", "url scheme 'ftp' not supported"),
    ("a.zip\t\t1\t", "empty url"),
])
def test_bad_rows_name_file_and_line(tmp_path, row, message):
    path = write(tmp_path, HEADER + "ok.zip\tok.zip\t\t\n" + row + "\n")
    with pytest.raises(ValueError, match=f"{path}:3: .*{message}".replace("(", r"\(").replace(")", r"\)")):
        read_manifest(path)


def test_duplicates_header_and_missing(tmp_path):
    path = write(tmp_path, HEADER + "a.zip\ta.zip\t\t\nb.zip\tb.zip\t\t\na.zip\tc.zip\t\t\n")
    with pytest.raises(ValueError, match=rf"{path}:4: duplicate archive name 'a.zip' \(first at {path}:2\)"):
        read_manifest(path)
    path = write(tmp_path, "name\turl\tsize\n")
    with pytest.raises(ValueError, match=rf"{path}:1: header must be"):
        read_manifest(path)
    with pytest.raises(FileNotFoundError, match="nope.tsv"):
        read_manifest(tmp_path / "nope.tsv")


def test_resolve_url_and_select(tmp_path):
    path = write(tmp_path, HEADER + "a.zip\traw data/a.zip\t\t\nb.zip\thttp://h/b.zip\t\t\n")
    a, b = read_manifest(path)
    assert resolve_url(a, "http://mirror/kitti") == "http://mirror/kitti/raw%20data/a.zip"
    assert resolve_url(b, None) == "http://h/b.zip"
    assert resolve_url(b, "http://mirror/kitti/") == "http://mirror/kitti/b.zip"  # a flat mirror wins
    url = resolve_url(a, str(tmp_path))
    assert url.startswith("file://") and local_path(url) == tmp_path / "raw data" / "a.zip"
    with pytest.raises(ValueError, match="relative and no --base-url"):
        resolve_url(a, None)
    assert [e.name for e in select_entries([a, b], ["b.zip"])] == ["b.zip"]
    with pytest.raises(ValueError, match="not in the manifest: c.zip"):
        select_entries([a, b], ["c.zip"])
