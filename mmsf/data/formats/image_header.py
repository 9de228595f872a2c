"""An image's size from its header alone, so that a decoder is never asked to allocate a hostile size.

A PNG of 16000 x 16000 zero pixels compresses to 748 KB and decodes to 768 MB (uint8 RGB), and the
float copies made from it to several GB; cv2 cannot read a header without decoding, so the formats the
readers accept are parsed here: PNG (IHDR), JPEG (the first SOF marker), BMP, PNM (P1..P6) and TIFF
(the first IFD's ImageWidth / ImageLength). ``None`` for anything else: the decoder's own limit
(OpenCV's ``CV_IO_MAX_IMAGE_PIXELS``, 2^30) is then all there is. ``check_image_size`` is the cap every
image decoder of the package applies first (``kitti_raw.decode_image``, the KITTI 2015 16-bit readers).
"""

from __future__ import annotations

import struct

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, extended, progressive, lossless, ...), not DHT / JPG / DAC
__all__ = ["MAX_PIXELS", "check_image_size", "image_size"]
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            pos += 2
            continue
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if marker in _SOF:
            if pos + 9 > len(data):
                return None
            height, width = struct.unpack_from(">HH", data, pos + 5)
            return width, height
        if marker == 0xDA:  # start of scan before any frame header
            return None
        pos += 2 + length
    return None


def _pnm_size(data: bytes) -> tuple[int, int] | None:
    fields: list[int] = []
    for line in data[2:4096].split(b"\n"):
        for token in line.split(b"#", 1)[0].split():
            if not token.isdigit():
                return None
            fields.append(int(token))
            if len(fields) == 2:
                return fields[0], fields[1]
    return None


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    order = "<" if data[:2] == b"II" else ">"
    if len(data) < 8:
        return None
    (offset,) = struct.unpack_from(order + "I", data, 4)
    if offset + 2 > len(data):
        return None
    (count,) = struct.unpack_from(order + "H", data, offset)
    size: dict[int, int] = {}
    for i in range(count):
        entry = offset + 2 + 12 * i
        if entry + 12 > len(data):
            return None
        tag, kind = struct.unpack_from(order + "HH", data, entry)
        if tag in (256, 257):  # ImageWidth, ImageLength: SHORT or LONG
            fmt = "H" if kind == 3 else "I"
            size[tag] = struct.unpack_from(order + fmt, data, entry + 8)[0]
    return (size[256], size[257]) if len(size) == 2 else None


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the header of PNG, JPEG, BMP, PNM or TIFF bytes, else None (unknown format
    or a header too damaged to read: the decoder then reports it)."""
    try:
        if data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR":
            return struct.unpack_from(">II", data, 16)
        if data[:2] == b"\xff\xd8":
            return _jpeg_size(data)
        if data[:2] == b"BM" and len(data) >= 26:
            width, height = struct.unpack_from("<ii", data, 18)
            return abs(width), abs(height)  # a negative height means top-down rows
        if data[:1] == b"P" and data[1:2] in b"123456" and len(data) > 2:
            return _pnm_size(data)
        if data[:4] in (b"II*\x00", b"MM\x00*"):
            return _tiff_size(data)
    except struct.error:
        return None
    return None


# Pixels an image may have before it is decoded (``check_image_size``, on its header): 64 MP, 52x a
# KITTI frame and above any camera this project meets; decoding one costs 192 MB and the float copies of
# inference several times more, so a hostile 748 KB PNG of 16000 x 16000 zeros is refused instead.
MAX_PIXELS = 64_000_000


def check_image_size(data: bytes, name: str, *, max_pixels: int | None = MAX_PIXELS) -> None:
    """ValueError naming ``name`` and its size when the header says it has more than ``max_pixels``."""
    size = image_size(data) if max_pixels is not None else None
    if size is not None and size[0] * size[1] > max_pixels:
        raise ValueError(f"{name}: {size[0]}x{size[1]} px ({size[0] * size[1] / 1e6:.1f} MP) is more than "
                         f"the {max_pixels / 1e6:g} MP an image may have; refusing to decode it")
