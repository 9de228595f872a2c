"""Read WebDataset tars as samples whose fields are loaded on demand.

For a local tar (a path or a ``file:`` url) only the member *headers* are read while iterating; a
field's bytes are read with one ``os.pread`` when the consumer asks for it (``sample[name]``), or
handed out as a view of the memory-mapped tar (``sample.view(name)``: no copy; the loader decodes
images from it). The loader stores
8-frame runs and cuts one 5-frame window from each, so it reads 10 of 16 images, with one copy
each, instead of streaming every member through tarfile's 10 KiB records; and a sample waiting in
a shuffle buffer costs a few hundred bytes instead of ~17 MB. Other urls (``http://``, ``pipe:``,
object stores) are streamed by webdataset as usual and yield plain dicts.

Integrity: a local tar beside an ``index.json`` that records it (``mmsf.data.shards.index``) is checked
against it: its size when it is opened (a truncated or grown tar is an unreadable shard) and the
CRC-32 of each member when that member is read (``CorruptMember``), so exactly the bytes a consumer
uses are verified, at ~0.3 ms per MB. Indexes without ``member_crc32`` (older shard sets) and
streamed urls are read unchecked.

Grouping follows webdataset exactly (``webdataset.tariterators.base_plus_ext``, suffixes lowercased,
consecutive members with the same key form a sample), so both readers give the same samples.
"""

from __future__ import annotations

import json
import mmap
import os
import tarfile
import zlib
from collections.abc import Callable, Iterator, Mapping
from urllib.parse import urlparse

from webdataset.tariterators import base_plus_ext, group_by_keys, tar_file_expander, url_opener

from mmsf.data.shards.index_schema import check_index


class MemberError(ValueError):
    """A member of a tar cannot be used (base of the two below)."""


class TruncatedMember(MemberError):
    """A member's data runs past the end of the tar."""


class CorruptMember(MemberError):
    """A member's bytes differ from what the shard index recorded, or the index does not list it."""


INDEX_NAME = "index.json"  # as mmsf.data.shards.index.INDEX_NAME (not imported: shards imports numpy etc.)
_index_cache: dict[str, tuple[tuple[int, int], dict]] = {}


def recorded_entry(tar_path: str) -> dict | None:
    """The ``index.json`` entry of ``tar_path`` (the index beside it), or None when there is no index.

    Cached per process while the index file is unchanged. An index that exists but cannot be read,
    or does not list the tar, is an error (ValueError naming both).
    """
    folder, name = os.path.split(os.path.abspath(tar_path))
    index_path = os.path.join(folder, INDEX_NAME)
    try:
        st = os.stat(index_path)
    except FileNotFoundError:
        return None
    stamp = (st.st_mtime_ns, st.st_size)
    cached = _index_cache.get(index_path)
    if cached is None or cached[0] != stamp:
        try:
            with open(index_path, encoding="utf-8") as fh:
                index = json.load(fh)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{index_path}: unreadable shard index ({exc!r})") from None
        entries = {e["name"]: e for e in check_index(index, index_path)["shards"]}
        cached = _index_cache[index_path] = (stamp, entries)
    if name not in cached[1]:
        raise ValueError(f"{tar_path}: not listed in {index_path}")
    return cached[1][name]


class _TarFile:
    """An open tar; closed when the last sample (and view) that reads from it is gone."""

    def __init__(self, path: str, *, verify: bool = True):
        self.path = path
        entry = recorded_entry(path) if verify else None
        self.fd = os.open(path, os.O_RDONLY)
        self.size = os.fstat(self.fd).st_size
        self._map: mmap.mmap | None = None
        # member name -> CRC-32 recorded by the writer; None: nothing recorded, nothing checked
        self.crc32: dict[str, int] | None = None if entry is None else entry.get("member_crc32")
        if entry is not None and entry.get("bytes") is not None and entry["bytes"] != self.size:
            raise tarfile.ReadError(f"{path}: {self.size} bytes, {INDEX_NAME} records {entry['bytes']} "
                                    f"(truncated or changed after it was written)")

    def check(self, name: str, data) -> None:
        """Raise ``CorruptMember`` unless ``data`` has the CRC-32 recorded for member ``name``."""
        if self.crc32 is None:
            return
        expected = self.crc32.get(name)
        if expected is None:
            raise CorruptMember(f"{name}: member not recorded in the shard's {INDEX_NAME}")
        if zlib.crc32(data) != expected:
            raise CorruptMember(f"{name}: bytes differ from those recorded in {INDEX_NAME} (CRC-32 mismatch: "
                                "the tar was changed or damaged after it was written)")

    def read(self, offset: int, size: int, name: str) -> bytes:
        data = os.pread(self.fd, size, offset)
        if len(data) != size:
            raise TruncatedMember(f"{name}: member truncated ({len(data)} of {size} bytes in the tar)")
        return data

    def view(self, offset: int, size: int, name: str) -> memoryview:
        """The member's bytes in the page cache, without a copy (read-only memory map of the tar).

        The range is checked against the file size first, so a tar that is already truncated is an
        error naming the member; one truncated *while* it is read raises SIGBUS (tars are written
        once and renamed into place, so only an outside process can do that).
        """
        if offset + size > self.size:
            raise TruncatedMember(f"{name}: member truncated ({max(0, self.size - offset)} of {size} bytes "
                                  f"in the tar)")
        if size == 0:
            return memoryview(b"")
        if self._map is None:
            self._map = mmap.mmap(self.fd, 0, prot=mmap.PROT_READ)
        return memoryview(self._map)[offset:offset + size]

    def __del__(self):
        if getattr(self, "fd", None) is not None:
            os.close(self.fd)
            self.fd = None


class LazySample(Mapping):
    """``{"__key__", "__url__", field -> bytes}``; a field's bytes are read when first accessed."""

    def __init__(self, tar: _TarFile, key: str, url: str):
        self._tar, self._members, self._names = tar, {}, {}
        self._values: dict[str, object] = {"__key__": key, "__url__": url}

    def _add(self, field: str, offset: int, size: int, member: str) -> None:
        self._members[field] = (offset, size)
        self._names[field] = member  # the tar member's own name (the field is lowercased)

    def __getitem__(self, name: str):
        if name in self._values:
            return self._values[name]
        if name not in self._members:
            raise KeyError(name)
        offset, size = self._members[name]
        member = f"{self._values['__key__']}.{name}"
        data = self._tar.read(offset, size, member)
        self._tar.check(self._names[name], data)
        return data

    def view(self, name: str) -> memoryview:
        """A field's bytes without a copy (see ``_TarFile.view``); for decoders that take a buffer."""
        if name not in self._members:
            raise KeyError(name)
        offset, size = self._members[name]
        data = self._tar.view(offset, size, f"{self._values['__key__']}.{name}")
        self._tar.check(self._names[name], data)
        return data

    def __iter__(self):
        yield from self._values
        yield from self._members

    def __len__(self) -> int:
        return len(self._values) + len(self._members)

    def __contains__(self, name) -> bool:
        return name in self._values or name in self._members


def local_tar_path(url: str) -> str | None:
    """The file behind ``url`` when it is a local path or a ``file:`` url, else None."""
    parsed = urlparse(url)
    if parsed.scheme == "file":
        return parsed.path
    if parsed.scheme == "" or (len(parsed.scheme) == 1 and os.name == "nt"):
        return url
    return None


def local_samples(url: str, *, verify: bool = True) -> Iterator[LazySample]:
    """Samples of a local tar, headers only; raises ``tarfile.ReadError`` / ``OSError`` on a bad tar
    (``ValueError`` on an unreadable index). ``verify``: check against the index (module docstring)."""
    tar = _TarFile(local_tar_path(url), verify=verify)
    current: LazySample | None = None
    with tarfile.open(fileobj=_HeaderReader(tar), mode="r:") as archive:
        for member in archive:
            if not member.isreg():
                continue
            prefix, suffix = base_plus_ext(member.name)
            if prefix is None:
                continue
            if current is None or prefix != current["__key__"]:
                if current is not None:
                    yield current
                current = LazySample(tar, prefix, url)
            current._add(suffix.lower(), member.offset_data, member.size, member.name)
    if current is not None:
        yield current


class _HeaderReader:
    """A minimal seekable file for ``tarfile`` on top of ``pread``: tarfile reads the 512-byte headers
    and seeks over member data, so the data itself is never read here."""

    def __init__(self, tar: _TarFile):
        self.tar, self.pos = tar, 0

    def read(self, size: int = -1) -> bytes:
        if size is None or size < 0:
            size = max(0, self.tar.size - self.pos)
        data = os.pread(self.tar.fd, size, self.pos)
        self.pos += len(data)
        return data

    def seek(self, offset: int, whence: int = 0) -> int:
        self.pos = {0: offset, 1: self.pos + offset, 2: self.tar.size + offset}[whence]
        return self.pos

    def tell(self) -> int:
        return self.pos


def iter_samples(urls: Iterator[str], *, on_error: Callable[[Exception, str], None],
                 mark_errors: bool = False) -> Iterator[Mapping | None]:
    """Samples of each url in turn (lazy for local tars, streamed by webdataset otherwise).

    ``on_error(exc, url)`` is called for an unreadable tar (it may raise); the samples read before
    the error are kept, the rest of that tar is skipped. ``mark_errors``: yield None after each such
    error, so that a consumer of an endless url stream where no tar is readable gets control back.
    """
    errors: list[Exception] = []

    def noted(exc: Exception, url: str) -> None:
        errors.append(exc)
        on_error(exc, url)

    for url in urls:
        errors.clear()
        if local_tar_path(url) is None:
            yield from _streamed_samples(url, on_error=noted)
        else:
            try:
                yield from local_samples(url)
            except (OSError, tarfile.TarError, ValueError) as exc:
                noted(exc, url)
        if errors and mark_errors:
            yield None


def _streamed_samples(url: str, *, on_error: Callable[[Exception, str], None]) -> Iterator[dict]:
    def handler(exn: Exception) -> bool:
        on_error(exn, url)
        return True

    # a 4 MiB read buffer: tarfile streams members in 10 KiB records
    streams = url_opener([{"url": url}], handler=handler, bufsize=4 << 20)
    yield from group_by_keys(tar_file_expander(streams, handler=handler), handler=handler)
