"""EXIF in pure Python: find it in a JPEG or PNG, fix its orientation, put it back.

OpenCV's encoders drop EXIF, and photogrammetry needs it (FocalLength, Make, Model
tell COLMAP the camera). We keep the source's EXIF block as bytes (the TIFF
structure that starts with ``II*\\0`` or ``MM\\0*``) and insert it into the encoded
output: a JPEG APP1 ``Exif\\0\\0`` segment, or a PNG ``eXIf`` chunk.

Orientation: the enhancement works on upright pixels (:func:`apply_orientation`
does what ``cv2.imread`` does with its default flags), so the copied EXIF must say
Orientation = 1, and for the four transposing orientations the pixel dimensions
swap. :func:`normalized` patches both in place in a copy; nothing else changes,
so offsets inside the block stay valid.

TIFF output keeps no EXIF: OpenCV 4.11 has no metadata writer, and rewriting a
TIFF's own IFDs is out of scope (the enhance summary says so per file).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

ORIENTATION = 0x0112
MAKE, MODEL = 0x010F, 0x0110
EXIF_IFD = 0x8769
FOCAL_LENGTH = 0x920A
PIXEL_X, PIXEL_Y = 0xA002, 0xA003

_TYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8}
_EXIF_HEADER = b"Exif\x00\x00"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class ExifError(ValueError):
    """A malformed EXIF block (the caller drops it and says so)."""


# --- finding the block ------------------------------------------------------------------

def _jpeg_segments(data: bytes):
    """(marker, start, end) of each JPEG header segment before the scan data."""
    if data[:2] != b"\xff\xd8":
        return
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length field
            pos += 2
            continue
        length = struct.unpack(">H", data[pos + 2:pos + 4])[0]
        yield marker, pos, pos + 2 + length
        if marker == 0xDA:  # start of scan: the rest is entropy-coded data
            return
        pos += 2 + length


def from_jpeg(data: bytes) -> bytes | None:
    """The TIFF-structured EXIF block of a JPEG, or None."""
    for marker, start, end in _jpeg_segments(data):
        if marker == 0xE1 and data[start + 4:start + 10] == _EXIF_HEADER:
            return bytes(data[start + 10:end])
    return None


def _png_chunks(data: bytes):
    """(type, start, end) of each PNG chunk (end includes the CRC)."""
    if data[:8] != _PNG_SIGNATURE:
        return
    pos = 8
    while pos + 8 <= len(data):
        length = struct.unpack(">I", data[pos:pos + 4])[0]
        kind = data[pos + 4:pos + 8]
        yield kind, pos, pos + 12 + length
        if kind == b"IEND":
            return
        pos += 12 + length


def from_png(data: bytes) -> bytes | None:
    """The ``eXIf`` chunk's data of a PNG, or None."""
    for kind, start, end in _png_chunks(data):
        if kind == b"eXIf":
            return bytes(data[start + 8:end - 4])
    return None


def from_file_bytes(data: bytes) -> bytes | None:
    if data[:2] == b"\xff\xd8":
        return from_jpeg(data)
    if data[:8] == _PNG_SIGNATURE:
        return from_png(data)
    return None


# --- reading and patching tags ----------------------------------------------------------

def _byte_order(tiff: bytes) -> str:
    if tiff[:4] == b"II*\x00":
        return "<"
    if tiff[:4] == b"MM\x00*":
        return ">"
    raise ExifError("not a TIFF-structured EXIF block")


def _entries(tiff: bytes, ifd_offset: int, order: str):
    """(tag, type, count, value_position) for each entry of one IFD."""
    if ifd_offset + 2 > len(tiff):
        raise ExifError("IFD offset outside the EXIF block")
    count = struct.unpack(order + "H", tiff[ifd_offset:ifd_offset + 2])[0]
    for i in range(count):
        pos = ifd_offset + 2 + 12 * i
        if pos + 12 > len(tiff):
            raise ExifError("IFD runs past the end of the EXIF block")
        tag, kind, n = struct.unpack(order + "HHI", tiff[pos:pos + 8])
        size = _TYPE_SIZES.get(kind, 1) * n
        if size <= 4:
            value_pos = pos + 8
        else:
            value_pos = struct.unpack(order + "I", tiff[pos + 8:pos + 12])[0]
        yield tag, kind, n, value_pos


def _ifds(tiff: bytes):
    """(name, offset) of IFD0 and, when present, the Exif sub-IFD."""
    order = _byte_order(tiff)
    ifd0 = struct.unpack(order + "I", tiff[4:8])[0]
    found = [("ifd0", ifd0)]
    for tag, kind, n, value_pos in _entries(tiff, ifd0, order):
        if tag == EXIF_IFD:
            found.append(("exif", struct.unpack(order + "I", tiff[value_pos:value_pos + 4])[0]))
    return order, found


def _value(tiff: bytes, order: str, kind: int, n: int, pos: int):
    if kind == 2:
        return tiff[pos:pos + n].split(b"\x00", 1)[0].decode("latin-1").strip()
    if kind == 3:
        return struct.unpack(order + "H", tiff[pos:pos + 2])[0]
    if kind == 4:
        return struct.unpack(order + "I", tiff[pos:pos + 4])[0]
    if kind in (5, 10):
        num, den = struct.unpack(order + ("II" if kind == 5 else "ii"), tiff[pos:pos + 8])
        return num / den if den else None
    return None


def read_tags(tiff: bytes) -> dict:
    """The few tags we care about, by name: make, model, orientation, focal_length, pixel_x/y."""
    names = {MAKE: "make", MODEL: "model", ORIENTATION: "orientation",
             FOCAL_LENGTH: "focal_length", PIXEL_X: "pixel_x", PIXEL_Y: "pixel_y"}
    order, ifds = _ifds(tiff)
    tags = {}
    for _, offset in ifds:
        for tag, kind, n, pos in _entries(tiff, offset, order):
            if tag in names:
                tags[names[tag]] = _value(tiff, order, kind, n, pos)
    return tags


def orientation(tiff: bytes | None) -> int:
    """EXIF Orientation (1..8); 1 when absent or malformed."""
    if not tiff:
        return 1
    try:
        value = read_tags(tiff).get("orientation", 1)
    except (ExifError, struct.error):
        return 1
    return value if value in range(1, 9) else 1


def normalized(tiff: bytes, transposed: bool) -> bytes:
    """A copy with Orientation = 1 and, if ``transposed``, PixelX/YDimension swapped."""
    out = bytearray(tiff)
    order, ifds = _ifds(tiff)
    dims = {}
    for _, offset in ifds:
        for tag, kind, n, pos in _entries(tiff, offset, order):
            if tag == ORIENTATION and kind == 3:
                out[pos:pos + 2] = struct.pack(order + "H", 1)
            elif tag in (PIXEL_X, PIXEL_Y) and kind in (3, 4):
                dims[tag] = (kind, pos)
    if transposed and len(dims) == 2:
        (kx, px), (ky, py) = dims[PIXEL_X], dims[PIXEL_Y]
        size = {3: 2, 4: 4}
        vx, vy = bytes(out[px:px + size[kx]]), bytes(out[py:py + size[ky]])
        x = struct.unpack(order + ("H" if kx == 3 else "I"), vx)[0]
        y = struct.unpack(order + ("H" if ky == 3 else "I"), vy)[0]
        out[px:px + size[kx]] = struct.pack(order + ("H" if kx == 3 else "I"), y)
        out[py:py + size[ky]] = struct.pack(order + ("H" if ky == 3 else "I"), x)
    return bytes(out)


def apply_orientation(image: np.ndarray, value: int) -> np.ndarray:
    """Turn stored pixels upright, exactly as ``cv2.imread`` does for EXIF ``value``."""
    import cv2
    if value == 2:
        return cv2.flip(image, 1)
    if value == 3:
        return cv2.flip(image, -1)
    if value == 4:
        return cv2.flip(image, 0)
    if value in (5, 6, 7, 8):
        image = cv2.transpose(image)
        flip = {5: None, 6: 1, 7: -1, 8: 0}[value]
        return image if flip is None else cv2.flip(image, flip)
    return image


# --- writing the block back -------------------------------------------------------------

def into_jpeg(jpeg: bytes, tiff: bytes) -> bytes:
    """``jpeg`` with its EXIF replaced by ``tiff`` (after SOI and a JFIF APP0, if any)."""
    payload = _EXIF_HEADER + tiff
    if len(payload) + 2 > 0xFFFF:
        raise ExifError("EXIF block too large for one JPEG APP1 segment")
    segment = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    insert_at, drop = 2, []
    for marker, start, end in _jpeg_segments(jpeg):
        if marker == 0xE0 and insert_at == start:
            insert_at = end
        if marker == 0xE1 and jpeg[start + 4:start + 10] == _EXIF_HEADER:
            drop.append((start, end))
    for start, end in reversed(drop):
        jpeg = jpeg[:start] + jpeg[end:]
    return jpeg[:insert_at] + segment + jpeg[insert_at:]


def into_png(png: bytes, tiff: bytes) -> bytes:
    """``png`` with an ``eXIf`` chunk holding ``tiff``, placed before the first IDAT."""
    chunk = struct.pack(">I", len(tiff)) + b"eXIf" + tiff
    chunk += struct.pack(">I", zlib.crc32(chunk[4:]) & 0xFFFFFFFF)
    out, inserted = bytearray(png[:8]), False
    for kind, start, end in _png_chunks(png):
        if kind == b"eXIf":
            continue
        if kind == b"IDAT" and not inserted:
            out += chunk
            inserted = True
        out += png[start:end]
    if not inserted:
        raise ExifError("PNG without image data")
    return bytes(out)
