"""CRC-32 test of every zip member while the archive streams in (no second pass over the file).

``ZipStreamCheck.feed(view)`` takes the archive's bytes in order. It parses each local file
header, CRC-checks the member's data as it passes (stored: crc32 of the bytes; deflated: crc32 of
``zlib.decompressobj(-15)``'s output), checks the data descriptor when the header defers sizes and
CRC to one, and stops at the central directory. ``finish(path)`` then reads the central directory
of the finished file with ``zipfile`` and cross-checks it against what streamed past: every member
seen, at the same offset, with the same name, method, sizes and CRC, and the directory starting
where the member data ended.

What it cannot follow (encryption, compression other than stored/deflate, a stored member whose
sizes are deferred to a data descriptor, bytes before the first header, an unknown record) makes
it *inconclusive*: ``finish`` returns False and the caller runs the full ``ZipFile.testzip`` pass,
so a member is never left unchecked.
"""

from __future__ import annotations

import struct
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

LOCAL_SIG = b"PK\x03\x04"
DESCRIPTOR_SIG = b"PK\x07\x08"
DIRECTORY_SIGS = (b"PK\x01\x02", b"PK\x05\x06", b"PK\x06\x06")  # central entry, EOCD, zip64 EOCD
LOCAL_HEADER = struct.Struct("<4sHHHHHIIIHH")  # 30 bytes
FLAG_ENCRYPTED, FLAG_DESCRIPTOR, FLAG_STRONG, FLAG_UTF8 = 0x1, 0x8, 0x40, 0x800
INFLATE_IN = 256 << 10  # input slice per decompress call: bounds the copies of unconsumed input
INFLATE_OUT = 4 << 20  # output cap per decompress call: bounds memory on highly compressed members


class ZipCorrupt(Exception):
    """The archive's bytes are wrong; the message names the member."""


@dataclass
class _Member:
    name: str
    offset: int  # of its local header in the archive
    method: int
    crc: int = 0  # from the local header or its data descriptor
    compress_size: int = 0
    file_size: int = 0


class ZipStreamCheck:
    """Incremental CRC test of a zip archive fed front to back (state: position and current member)."""

    def __init__(self) -> None:
        self.offset = 0  # archive bytes fed so far
        self.members: list[_Member] = []
        self.error: str | None = None  # first corruption seen (reported by finish)
        self.unsupported: str | None = None  # why it gave up (finish -> testzip fallback)
        self.directory_offset: int | None = None  # where the central directory starts
        self._pending = bytearray()  # header / descriptor bytes not yet complete
        self._record_start = 0  # archive offset of the first byte in _pending
        self._state = "header"  # header | data | descriptor | directory | stop
        self._member: _Member | None = None
        self._remaining = 0  # compressed bytes of the current member still to come (if known)
        self._consumed = 0  # compressed bytes of the current member seen
        self._produced = 0  # uncompressed bytes of the current member
        self._crc = 0
        self._inflate = None
        self._zip64 = False  # current member has a zip64 extra: 8-byte descriptor sizes
        self._sized = True  # current member's compressed size is known from its header

    def _give_up(self, why: str) -> None:
        self.unsupported, self._state = why, "stop"

    def _corrupt(self, why: str) -> None:
        if self.error is None:
            self.error = why
        self._state = "stop"

    def feed(self, view) -> None:
        """Consume the next bytes of the archive (a bytes-like object; not copied for member data)."""
        view = memoryview(view).cast("B")
        pos, end = 0, len(view)
        while pos < end and self._state not in ("directory", "stop"):
            if not self._pending:
                self._record_start = self.offset + pos  # a header or descriptor may start here
            if self._state == "data":
                pos += self._data(view[pos:end])
            else:
                pos += self._fill(view[pos:end])
        self.offset += end

    def _fill(self, view) -> int:
        """Collect header/descriptor bytes; parse once enough are there. Returns bytes taken."""
        need = self._need()
        take = min(need - len(self._pending), len(view))
        self._pending += view[:take]
        if len(self._pending) == need == self._need():  # complete (the length no longer grows)
            if self._state == "header":
                self._header()
            else:
                self._descriptor()
        return take

    def _need(self) -> int:
        p = self._pending
        if self._state == "descriptor":
            sizes = 16 if self._zip64 else 8
            if len(p) < 4:
                return 4
            return (4 if p[:4] == DESCRIPTOR_SIG and self._crc != 0x08074B50 else 0) + 4 + sizes
        if len(p) < 4 or p[:4] != LOCAL_SIG:
            return 4
        if len(p) < LOCAL_HEADER.size:
            return LOCAL_HEADER.size
        name_len, extra_len = struct.unpack_from("<HH", p, 26)
        return LOCAL_HEADER.size + name_len + extra_len

    def _header(self) -> None:
        p, start = self._pending, self._record_start
        if p[:4] != LOCAL_SIG:
            if bytes(p) in DIRECTORY_SIGS:
                self.directory_offset, self._state = start, "directory"
            else:
                self._give_up(f"unknown record {bytes(p)!r} at offset {start}")
            return
        (_, _, flags, method, _, _, crc, csize, usize, name_len, extra_len) = LOCAL_HEADER.unpack_from(p)
        name_raw = bytes(p[LOCAL_HEADER.size:LOCAL_HEADER.size + name_len])
        extra = bytes(p[LOCAL_HEADER.size + name_len:])
        name = name_raw.decode("utf-8" if flags & FLAG_UTF8 else "cp437", errors="replace")
        self._pending = bytearray()
        if flags & (FLAG_ENCRYPTED | FLAG_STRONG):
            return self._give_up(f"zip member {name!r} is encrypted")
        if method not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            return self._give_up(f"zip member {name!r} uses compression method {method}")
        self._zip64 = False
        if csize == 0xFFFFFFFF or usize == 0xFFFFFFFF:
            sizes = self._zip64_sizes(extra, usize=usize, csize=csize)
            if sizes is None:
                return self._give_up(f"zip member {name!r}: unreadable zip64 extra field")
            usize, csize = sizes
        elif self._has_zip64_extra(extra):
            self._zip64 = True
        deferred = bool(flags & FLAG_DESCRIPTOR)
        if deferred and method == zipfile.ZIP_STORED:
            # Where stored data ends is only known from the central directory, at the very end.
            return self._give_up(f"stored zip member {name!r} has a data descriptor")
        if method == zipfile.ZIP_STORED and csize != usize:
            return self._give_up(f"stored zip member {name!r} has different sizes")
        self._member = _Member(name=name, offset=start, method=method, crc=crc, compress_size=csize,
                               file_size=usize)
        self._sized = not deferred
        self._remaining, self._consumed, self._produced, self._crc = csize, 0, 0, 0
        self._inflate = zlib.decompressobj(-15) if method == zipfile.ZIP_DEFLATED else None
        self._state = "data"
        if self._sized and csize == 0:  # nothing to stream (an empty deflate stream is 2 bytes, not 0)
            if method == zipfile.ZIP_STORED:
                self._end_member()
            else:
                self._corrupt(f"CRC error in zip member {name!r} (no deflate data)")

    @staticmethod
    def _has_zip64_extra(extra: bytes) -> bool:
        return ZipStreamCheck._extra_field(extra, 0x0001) is not None

    @staticmethod
    def _extra_field(extra: bytes, header_id: int) -> bytes | None:
        pos = 0
        while pos + 4 <= len(extra):
            tag, size = struct.unpack_from("<HH", extra, pos)
            if tag == header_id:
                return extra[pos + 4:pos + 4 + size]
            pos += 4 + size
        return None

    def _zip64_sizes(self, extra: bytes, *, usize: int, csize: int) -> tuple[int, int] | None:
        field = self._extra_field(extra, 0x0001)
        if field is None:
            return None
        self._zip64 = True
        values = [v for (v,) in struct.iter_unpack("<Q", field[:len(field) // 8 * 8])]
        if usize == 0xFFFFFFFF:
            if not values:
                return None
            usize = values.pop(0)
        if csize == 0xFFFFFFFF:
            if not values:
                return None
            csize = values.pop(0)
        return usize, csize

    def _data(self, view) -> int:
        """Member data: CRC it (inflating deflated data). Returns bytes taken."""
        take = min(self._remaining, len(view)) if self._sized else len(view)
        chunk = view[:take]
        if self._inflate is None:
            self._crc = zlib.crc32(chunk, self._crc)
            used = take
        else:
            used = self._inflate_some(chunk)
            if used is None:
                return take
        self._consumed += used
        if self._sized:
            self._remaining -= used
        if self._inflate is None:
            self._produced += used
            if self._remaining == 0:
                self._end_member()
        elif self._inflate.eof:
            if self._sized and self._remaining:
                self._corrupt(f"CRC error in zip member {self._member.name!r} (deflate data ends early)")
            elif self._sized:
                self._end_member()
            else:
                self._state = "descriptor"
        elif self._sized and self._remaining == 0:
            self._corrupt(f"CRC error in zip member {self._member.name!r} (deflate data incomplete)")
        return used

    def _inflate_some(self, chunk) -> int | None:
        """Inflate ``chunk`` (or its part up to the end of the deflate stream); returns bytes used."""
        inflate, used = self._inflate, 0
        try:
            while used < len(chunk) and not inflate.eof:
                piece = chunk[used:used + INFLATE_IN]
                data = piece
                while True:
                    out = inflate.decompress(data, INFLATE_OUT)
                    self._crc = zlib.crc32(out, self._crc)
                    self._produced += len(out)
                    data = inflate.unconsumed_tail
                    if inflate.eof or not data:
                        break
                used += len(piece) - (len(inflate.unused_data) if inflate.eof else 0)
        except zlib.error as exc:
            self._corrupt(f"CRC error in zip member {self._member.name!r} (bad deflate data: {exc})")
            return None
        return used

    def _descriptor(self) -> None:
        p = bytes(self._pending)
        self._pending = bytearray()
        if p[:4] == DESCRIPTOR_SIG and self._crc == 0x08074B50:
            return self._give_up(f"zip member {self._member.name!r}: ambiguous data descriptor")
        if p[:4] == DESCRIPTOR_SIG:
            p = p[4:]
        fmt = "<IQQ" if self._zip64 else "<III"
        self._member.crc, self._member.compress_size, self._member.file_size = struct.unpack(fmt, p)
        self._end_member()

    def _end_member(self) -> None:
        m = self._member
        if self._crc != m.crc:
            return self._corrupt(f"CRC error in zip member {m.name!r}")
        if self._produced != m.file_size or self._consumed != m.compress_size:
            return self._corrupt(f"CRC error in zip member {m.name!r} (sizes differ from its header)")
        self.members.append(m)
        self._member, self._inflate, self._state = None, None, "header"

    def finish(self, path: str | Path) -> bool:
        """True: every member checked and the central directory agrees. False: run testzip instead.

        Raises ZipCorrupt naming the member, or the errors of ``zipfile.ZipFile`` on a bad directory.
        """
        if self.error is not None:
            raise ZipCorrupt(self.error)
        if self._state != "directory":
            return False
        with zipfile.ZipFile(path) as zf:
            infos, directory = zf.infolist(), zf.start_dir
        if directory != self.directory_offset:
            raise ZipCorrupt(f"central directory starts at offset {directory}, "
                             f"the member data ends at {self.directory_offset}")
        seen = {m.offset: m for m in self.members}
        if len(infos) != len(self.members) or {i.header_offset for i in infos} != set(seen):
            raise ZipCorrupt(f"central directory lists {len(infos)} members, "
                             f"the archive holds {len(self.members)}")
        for info in infos:
            m = seen[info.header_offset]
            for field, listed, found in (("name", info.orig_filename, m.name),
                                         ("method", info.compress_type, m.method),
                                         ("CRC", info.CRC, m.crc),
                                         ("compressed size", info.compress_size, m.compress_size),
                                         ("size", info.file_size, m.file_size)):
                if listed != found:
                    raise ZipCorrupt(f"zip member {info.filename!r}: central directory {field} "
                                     f"{listed!r} differs from the member's {found!r}")
        return True
