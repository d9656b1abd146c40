"""EXIF in pure Python: find it in a JPEG, PNG or TIFF, fix its orientation, put it back.

OpenCV's encoders drop EXIF, and COLMAP needs it (FocalLength, Make, Model tell it the
camera). The source's EXIF block is kept as bytes (a TIFF structure) and inserted into
the encoded output: a JPEG APP1 ``Exif\\0\\0`` segment, a PNG ``eXIf`` chunk, or a TIFF
file's own IFD0 (:func:`tiff_parts`). The copy says Orientation = 1, because the pixels
written are upright (:func:`normalized`). Files are walked by :mod:`.containers`.
See docs/decisions/exif-copy.md for the TIFF layout and what is left behind.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from ..deps import cv2 as _cv2
from .containers import (APP0, APP1, PNG_SIGNATURE, SOS, TIFF_TYPE_SIZES, ContainerError, is_jpeg, is_tiff,
                         jpeg_segments, png_chunks, read_ifd, tiff_header)

ORIENTATION = 0x0112
MAKE, MODEL = 0x010F, 0x0110
EXIF_IFD = 0x8769
GPS_IFD = 0x8825
INTEROP_IFD = 0xA005
MAKER_NOTE = 0x927C
FOCAL_LENGTH = 0x920A
PIXEL_X, PIXEL_Y = 0xA002, 0xA003

# struct code of each numeric type's elements (rationals are two elements each)
_TYPE_CODES = {3: "H", 4: "I", 5: "I", 8: "h", 9: "i", 10: "i", 11: "f", 12: "d", 13: "I"}
# IFD0 tags that describe the photo, not the pixel layout: the ones carried over
# (ImageDescription, Make, Model, Orientation, X/YResolution, ResolutionUnit, Software,
# DateTime, Artist, Copyright)
_DESCRIPTIVE = {0x010E, MAKE, MODEL, ORIENTATION, 0x011A, 0x011B, 0x0128, 0x0131, 0x0132, 0x013B, 0x8298}
_EXIF_HEADER = b"Exif\x00\x00"


class ExifError(ContainerError):
    """A malformed EXIF block, or one that does not fit the output (the caller drops it and says so)."""


# --- finding the block ------------------------------------------------------------------

def _exif_segments(data):
    """The APP1 segments of a JPEG's header that hold EXIF (the header ends at the first scan)."""
    for segment in jpeg_segments(data):
        if segment.marker == SOS:
            return
        if segment.marker == APP1 and data[segment.start + 4:segment.start + 10] == _EXIF_HEADER:
            yield segment


def from_jpeg(data: bytes) -> bytes | None:
    """The TIFF-structured EXIF block of a JPEG, or None (also when its header breaks off before one)."""
    try:
        for segment in _exif_segments(data):
            return bytes(data[segment.start + 10:segment.end])
    except ContainerError:
        pass
    return None


def from_png(data: bytes) -> bytes | None:
    """The ``eXIf`` chunk's data of a PNG, or None."""
    for kind, start, end in png_chunks(data):
        if kind == b"eXIf":
            return bytes(data[start + 8:end - 4])
    return None


def from_file_bytes(data: bytes) -> bytes | None:
    if is_jpeg(data):
        return from_jpeg(data)
    if data[:8] == PNG_SIGNATURE:
        return from_png(data)
    if is_tiff(data):
        return from_tiff(data)
    return None


# --- reading and patching tags ----------------------------------------------------------

def _ifds(tiff: bytes):
    """(byte order, [(name, offset)]) of IFD0 and, when present, the Exif sub-IFD."""
    order, ifd0 = tiff_header(tiff)
    found = [("ifd0", ifd0)]
    for entry in read_ifd(tiff, ifd0, order)[0]:
        if entry.tag == EXIF_IFD:
            found.append(("exif", struct.unpack_from(order + "I", tiff, entry.value_at)[0]))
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
        for tag, kind, n, _, pos, _ in read_ifd(tiff, offset, order)[0]:
            if tag in names:
                tags[names[tag]] = _value(tiff, order, kind, n, pos)
    return tags


def orientation(tiff: bytes | None) -> int:
    """EXIF Orientation (1..8); 1 when absent or malformed."""
    if not tiff:
        return 1
    try:
        value = read_tags(tiff).get("orientation", 1)
    except (ContainerError, struct.error):
        return 1
    return value if value in range(1, 9) else 1


def normalized(tiff: bytes, transposed: bool) -> bytes:
    """A copy with Orientation = 1 and, if ``transposed``, PixelX/YDimension swapped."""
    out = bytearray(tiff)
    order, ifds = _ifds(tiff)
    dims = {}
    for _, offset in ifds:
        for tag, kind, n, _, pos, _ in read_ifd(tiff, offset, order)[0]:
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
    cv2 = _cv2()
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


# --- whole IFDs: reading, converting, laying out --------------------------------------

def _read_ifd(tiff, offset: int, order: str):
    """(entries, next_offset) of one IFD; entries are (tag, type, count, value bytes).

    Entries of an unknown type or whose value lies outside the data are left out.
    """
    entries, next_offset = read_ifd(tiff, offset, order)
    return [(e.tag, e.type, e.count, bytes(tiff[e.value_at:e.value_at + e.size])) for e in entries
            if e.type in TIFF_TYPE_SIZES and e.value_at + e.size <= len(tiff)], next_offset


def _convert(kind: int, count: int, raw: bytes, source: str, target: str) -> bytes:
    """``raw`` values of ``kind`` from byte order ``source`` to ``target``."""
    code = _TYPE_CODES.get(kind)
    if source == target or code is None:
        return raw
    n = count * (2 if kind in (5, 10) else 1)
    return struct.pack(f"{target}{n}{code}", *struct.unpack(f"{source}{n}{code}", raw))


def _pointer(entries, tag, order):
    for t, kind, n, raw in entries:
        if t == tag and kind in (4, 13) and n == 1:
            return struct.unpack(order + "I", raw)[0]
    return None


def _collect(tiff, order: str, ifd0: int):
    """(descriptive IFD0 entries, Exif IFD entries, GPS IFD entries) of a TIFF structure."""
    entries, _ = _read_ifd(tiff, ifd0, order)
    subs = []
    for tag in (EXIF_IFD, GPS_IFD):
        offset = _pointer(entries, tag, order)
        sub = []
        if offset:
            sub, _ = _read_ifd(tiff, offset, order)
            # Offsets inside these would point at the old positions once moved.
            sub = [e for e in sub if e[0] not in (INTEROP_IFD, MAKER_NOTE, EXIF_IFD, GPS_IFD)]
        subs.append(sub)
    return [e for e in entries if e[0] in _DESCRIPTIVE], subs[0], subs[1]


def _ifd_bytes(entries, at: int, order: str, next_offset: int = 0) -> bytes:
    """One IFD written at file offset ``at``, its long values right after it.

    ``entries``: (tag, type, count, value bytes) or (tag, type, count, None, field),
    the latter kept as its 4-byte value/offset field (data left where it is).
    """
    entries = sorted(entries, key=lambda e: e[0])
    head = bytearray(struct.pack(order + "H", len(entries)))
    values = bytearray()
    data_at = at + 2 + 12 * len(entries) + 4
    for entry in entries:
        tag, kind, n, raw = entry[:4]
        head += struct.pack(order + "HHI", tag, kind, n)
        if raw is None:
            head += entry[4]
        elif len(raw) <= 4:
            head += raw.ljust(4, b"\x00")
        else:
            head += struct.pack(order + "I", data_at + len(values))
            values += raw
            if len(values) % 2:
                values += b"\x00"  # values start on a word boundary
    head += struct.pack(order + "I", next_offset)
    return bytes(head + values)


def _layout(start: int, order: str, ifd0, exif_ifd, gps_ifd, ifd0_next: int = 0):
    """(bytes written at ``start``, offset of IFD0 in them): Exif IFD, GPS IFD, IFD0."""
    out = bytearray()
    ifd0 = [e for e in ifd0 if e[0] not in (EXIF_IFD, GPS_IFD)]
    for tag, sub in ((EXIF_IFD, exif_ifd), (GPS_IFD, gps_ifd)):
        if sub:
            at = start + len(out)
            out += _ifd_bytes(sub, at, order)
            ifd0.append((tag, 4, 1, struct.pack(order + "I", at)))
    ifd0_at = start + len(out)
    out += _ifd_bytes(ifd0, ifd0_at, order, ifd0_next)
    return bytes(out), ifd0_at


def _in_order(entries, source: str, target: str):
    return [(tag, kind, n, _convert(kind, n, raw, source, target)) for tag, kind, n, raw in entries]


def from_tiff(data) -> bytes | None:
    """A standalone EXIF block with a TIFF file's descriptive IFD0 tags and its Exif
    and GPS IFDs, or None when it has none of them (e.g. a TIFF written by OpenCV)."""
    order, ifd0_offset = tiff_header(data)
    ifd0, exif_ifd, gps_ifd = _collect(data, order, ifd0_offset)
    if not (ifd0 or exif_ifd or gps_ifd):
        return None
    header = (b"II*\x00" if order == "<" else b"MM\x00*")
    tail, ifd0_at = _layout(8, order, ifd0, exif_ifd, gps_ifd)
    return header + struct.pack(order + "I", ifd0_at) + tail


def tiff_parts(tiff, block: bytes) -> list:
    """Pieces of ``tiff`` (an encoded TIFF file) carrying ``block``'s EXIF; join to get the file.

    The new IFD0 = the file's own IFD0 entries (the encoder's structural tags, their
    out-of-line data untouched), the block's descriptive IFD0 tags, Orientation = 1
    and pointers to copies of the block's Exif and GPS IFDs. All of it is appended;
    the header's IFD0 offset is the only byte changed before the end of the file.
    """
    order, ifd0_offset = tiff_header(tiff)
    source, block_ifd0 = tiff_header(block)
    entries, next_ifd = read_ifd(tiff, ifd0_offset, order)
    descriptive, exif_ifd, gps_ifd = _collect(block, source, block_ifd0)
    replaced = {e[0] for e in descriptive} | {ORIENTATION, EXIF_IFD, GPS_IFD}
    # The encoder's own entries keep their value-or-offset field: their data stays where it is.
    own = [(e.tag, e.type, e.count, None, bytes(tiff[e.at + 8:e.at + 12])) for e in entries
           if e.tag not in replaced]
    ifd0 = own + [e for e in _in_order(descriptive, source, order) if e[0] != ORIENTATION]
    ifd0.append((ORIENTATION, 3, 1, struct.pack(order + "H", 1)))
    padding = (-len(tiff)) % 4
    tail, ifd0_at = _layout(len(tiff) + padding, order, ifd0, _in_order(exif_ifd, source, order),
                            _in_order(gps_ifd, source, order), next_ifd)
    view = memoryview(tiff)
    return [bytes(view[:4]) + struct.pack(order + "I", ifd0_at), view[8:], b"\x00" * padding + tail]


# --- writing the block back -------------------------------------------------------------

def jpeg_parts(jpeg, tiff: bytes) -> list:
    """Pieces of ``jpeg`` with its EXIF replaced by ``tiff`` (after SOI and a JFIF APP0, if any)."""
    payload = _EXIF_HEADER + tiff
    if len(payload) + 2 > 0xFFFF:
        raise ExifError("EXIF block too large for one JPEG APP1 segment")
    segment = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    view = memoryview(jpeg)
    insert_at = 2
    for marker, start, end in jpeg_segments(view):
        if marker != APP0 or insert_at != start:
            break
        insert_at = end
    drop = [(start, end) for _, start, end in _exif_segments(view)]
    parts, pos = [view[:insert_at], segment], insert_at
    for start, end in drop:
        if start >= pos:
            parts.append(view[pos:start])
            pos = end
    parts.append(view[pos:])
    return parts


def png_parts(png, tiff: bytes) -> list:
    """Pieces of ``png`` with an ``eXIf`` chunk holding ``tiff``, placed before the first IDAT."""
    chunk = struct.pack(">I", len(tiff)) + b"eXIf" + tiff
    chunk += struct.pack(">I", zlib.crc32(chunk[4:]) & 0xFFFFFFFF)
    view = memoryview(png)
    parts, inserted, pos = [], False, 0
    for kind, start, end in png_chunks(view):
        if kind == b"eXIf":
            parts.append(view[pos:start])
            pos = end
        elif kind == b"IDAT" and not inserted:
            parts += [view[pos:start], chunk]
            pos, inserted = start, True
    if not inserted:
        raise ExifError("PNG without image data")
    parts.append(view[pos:])
    return parts
