"""Manifests that would fetch the wrong thing or nothing: a relative url must stay under --base-url
(``../``, ``/path``, ``//host/`` are refused before any request), and a manifest with no archive rows
is an error, not a successful download of nothing."""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from mmsf.commands import download as download_cmd
from mmsf.commands import extract as extract_cmd
from mmsf.data.acquire.manifest import ArchiveEntry, resolve_url
from mmsf.synth.loopback import LoopbackServer

REPO = Path(__file__).resolve().parents[1]
HEADER = "name\turl\tsize\tsha256\n"


def _run(module, argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.run(parser.parse_args(argv))


def test_a_dotdot_url_cannot_leave_the_base_url(tmp_path):
    manifest = tmp_path / "archives.tsv"
    manifest.write_text(HEADER + "ok.zip\tok.zip\t\t\nsecret.zip\tsub/../../secret.zip\t\t\n")
    out = tmp_path / "dl"
    with LoopbackServer() as server:
        server.add("mirror/ok.zip", b"PK\x05\x06" + bytes(18))
        server.add("secret.zip", b"PK\x05\x06" + bytes(18))  # outside the mirror folder
        base = server.url("mirror/")
        secret = server.url("secret.zip")
        with pytest.raises(ValueError, match=re.escape(f"{manifest}:3: url 'sub/../../secret.zip' of "
                                                       f"'secret.zip' resolves to {secret}, outside "
                                                       f"--base-url {base}")):
            _run(download_cmd, ["--manifest", str(manifest), "--out", str(out), "--base-url", base,
                                "--no-progress"])
        assert server.requests == []  # refused before anything was fetched
    assert not out.exists()


@pytest.mark.parametrize("url", ["../x.zip", "/x.zip", "//evil.example/x.zip", "a/../../x.zip"])
def test_urls_leaving_the_base_are_refused(tmp_path, url):
    entry = ArchiveEntry(name="x.zip", url=url, size=None, sha256=None, source="m.tsv:2")
    for base in ("http://mirror.example/kitti/", str(tmp_path / "mirror")):
        with pytest.raises(ValueError, match=r"m\.tsv:2: url .* outside --base-url"):
            resolve_url(entry, base)
    inside = ArchiveEntry(name="x.zip", url="a/../b/x.zip", size=None, sha256=None, source="m.tsv:2")
    assert resolve_url(inside, "http://mirror.example/kitti") == "http://mirror.example/kitti/b/x.zip"


def test_a_header_only_manifest_fails(tmp_path):
    manifest = tmp_path / "archives.tsv"
    manifest.write_text("# KITTI raw\n" + HEADER + "\n")
    result = subprocess.run([sys.executable, "-m", "mmsf", "download", "--manifest", str(manifest), "--out",
                             str(tmp_path / "dl"), "--base-url", str(tmp_path), "--no-progress"],
                            capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)},
                            timeout=120)
    assert result.returncode != 0
    assert f"{manifest}: manifest lists no archives" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "dl").exists()
    (tmp_path / "zips").mkdir()
    with pytest.raises(ValueError, match=re.escape(f"{manifest}: manifest lists no archives")):
        _run(extract_cmd, ["--archives", str(tmp_path / "zips"), "--out", str(tmp_path / "raw"),
                           "--manifest", str(manifest), "--no-progress"])
