"""EXIF in pure Python: find it in a JPEG, PNG or TIFF, fix its orientation, put it back.

OpenCV's encoders drop EXIF, and photogrammetry needs it (FocalLength, Make, Model
tell COLMAP the camera). We keep the source's EXIF block as bytes (the TIFF
structure that starts with ``II*\\0`` or ``MM\\0*``) and insert it into the encoded
output: a JPEG APP1 ``Exif\\0\\0`` segment, a PNG ``eXIf`` chunk, or, for TIFF,
the file's own IFD0 (see :func:`tiff_parts`).

Orientation: the enhancement works on upright pixels (:func:`apply_orientation`
does what ``cv2.imread`` does with its default flags), so the copied EXIF must say
Orientation = 1, and for the four transposing orientations the pixel dimensions
swap. :func:`normalized` patches both in place in a copy; nothing else changes,
so offsets inside the block stay valid.

TIFF: a TIFF file is itself a TIFF structure, so its "EXIF" is the descriptive
tags of its IFD0 (Make, Model, Orientation, ...) plus its Exif and GPS sub-IFDs.
:func:`from_tiff` copies those into a compact standalone block (the strips and
other structural tags stay behind). OpenCV 4.11 writes no metadata into TIFF, so
:func:`tiff_parts` adds the block to the encoded file: the sub-IFDs and a new
IFD0 (the encoder's entries, the descriptive tags, Orientation = 1 and the
sub-IFD pointers, sorted by tag) are appended at the end and the header points
at the new IFD0. Pixel data and the encoder's out-of-line values stay where they
are, byte for byte. Values are converted when the source's byte order differs.
MakerNote and the Interoperability IFD are not carried over to TIFF: they may
hold offsets that a move breaks.

Bytes-like inputs: the parsers accept ``bytes`` and ``memoryview`` alike, so a
24 MP encoded buffer is never copied to add a few hundred bytes of EXIF
(:func:`jpeg_parts`, :func:`png_parts` and :func:`tiff_parts` return pieces to
write one after the other).
"""

from __future__ import annotations

import re
import struct
import zlib

import numpy as np

ORIENTATION = 0x0112
MAKE, MODEL = 0x010F, 0x0110
EXIF_IFD = 0x8769
GPS_IFD = 0x8825
INTEROP_IFD = 0xA005
MAKER_NOTE = 0x927C
FOCAL_LENGTH = 0x920A
PIXEL_X, PIXEL_Y = 0xA002, 0xA003

_TYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8, 13: 4}
# struct code of each numeric type's elements (rationals are two elements each)
_TYPE_CODES = {3: "H", 4: "I", 5: "I", 8: "h", 9: "i", 10: "i", 11: "f", 12: "d", 13: "I"}
# IFD0 tags that describe the photo, not the pixel layout: the ones carried over
# (ImageDescription, Make, Model, Orientation, X/YResolution, ResolutionUnit, Software,
# DateTime, Artist, Copyright)
_DESCRIPTIVE = {0x010E, MAKE, MODEL, ORIENTATION, 0x011A, 0x011B, 0x0128, 0x0131, 0x0132, 0x013B, 0x8298}
_EXIF_HEADER = b"Exif\x00\x00"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_FF = re.compile(rb"\xff")


class ExifError(ValueError):
    """A malformed EXIF block (the caller drops it and says so)."""


# --- finding the block ------------------------------------------------------------------

def _jpeg_segments(data: bytes):
    """(marker, start, end) of each JPEG header segment before the scan data.

    Stray bytes between segments are skipped up to the next 0xFF, and a stuffed
    FF 00 there is passed over, as libjpeg does (it only warns "extraneous bytes
    before marker"), so an APP1 after them is found as OpenCV finds it.
    """
    if data[:2] != b"\xff\xd8":
        return
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            found = _JPEG_FF.search(data, pos)  # re, not .find: data may be a memoryview
            if found is None:
                return
            pos = found.start()
            continue
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01, 0x00) or 0xD0 <= marker <= 0xD7:  # no length field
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


def is_tiff(data) -> bool:
    return data[:4] in (b"II*\x00", b"MM\x00*")


def from_file_bytes(data: bytes) -> bytes | None:
    if data[:2] == b"\xff\xd8":
        return from_jpeg(data)
    if data[:8] == _PNG_SIGNATURE:
        return from_png(data)
    if is_tiff(data):
        return from_tiff(data)
    return None


# --- reading and patching tags ----------------------------------------------------------

def _byte_order(tiff: bytes) -> str:
    if tiff[:4] == b"II*\x00":
        return "<"
    if tiff[:4] == b"MM\x00*":
        return ">"
    if tiff[:4] in (b"II+\x00", b"MM\x00+"):
        raise ExifError("BigTIFF is not supported")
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


# --- whole IFDs: reading, converting, laying out --------------------------------------

def _ifd_end(tiff, offset: int, order: str) -> int:
    """Where the entries of the IFD at ``offset`` end (its next-IFD offset follows)."""
    if offset < 8 or offset + 2 > len(tiff):
        raise ExifError("IFD offset outside the data")
    end = offset + 2 + 12 * struct.unpack(order + "H", tiff[offset:offset + 2])[0]
    if end + 4 > len(tiff):
        raise ExifError("IFD runs past the end of the data")
    return end


def _read_ifd(tiff, offset: int, order: str):
    """(entries, next_offset) of one IFD; entries are (tag, type, count, value bytes).

    Entries of an unknown type or whose value lies outside the data are left out.
    """
    end = _ifd_end(tiff, offset, order)
    entries = []
    for pos in range(offset + 2, end, 12):
        tag, kind, n = struct.unpack(order + "HHI", tiff[pos:pos + 8])
        if kind not in _TYPE_SIZES:
            continue
        size = _TYPE_SIZES[kind] * n
        if size <= 4:
            raw = bytes(tiff[pos + 8:pos + 8 + size])
        else:
            at = struct.unpack(order + "I", tiff[pos + 8:pos + 12])[0]
            if at + size > len(tiff):
                continue
            raw = bytes(tiff[at:at + size])
        entries.append((tag, kind, n, raw))
    return entries, struct.unpack(order + "I", tiff[end:end + 4])[0]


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
    order = _byte_order(data)
    ifd0, exif_ifd, gps_ifd = _collect(data, order, struct.unpack(order + "I", data[4:8])[0])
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
    order = _byte_order(tiff)
    source = _byte_order(block)
    ifd0_offset = struct.unpack(order + "I", tiff[4:8])[0]
    end = _ifd_end(tiff, ifd0_offset, order)
    descriptive, exif_ifd, gps_ifd = _collect(block, source, struct.unpack(source + "I", block[4:8])[0])
    replaced = {e[0] for e in descriptive} | {ORIENTATION, EXIF_IFD, GPS_IFD}
    own = []
    for pos in range(ifd0_offset + 2, end, 12):
        tag, kind, n = struct.unpack(order + "HHI", tiff[pos:pos + 8])
        if tag not in replaced:
            own.append((tag, kind, n, None, bytes(tiff[pos + 8:pos + 12])))
    ifd0 = own + [e for e in _in_order(descriptive, source, order) if e[0] != ORIENTATION]
    ifd0.append((ORIENTATION, 3, 1, struct.pack(order + "H", 1)))
    next_ifd = struct.unpack(order + "I", tiff[end:end + 4])[0]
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
    insert_at, drop = 2, []
    for marker, start, end in _jpeg_segments(view):
        if marker == 0xE0 and insert_at == start:
            insert_at = end
        if marker == 0xE1 and view[start + 4:start + 10] == _EXIF_HEADER:
            drop.append((start, end))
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
    for kind, start, end in _png_chunks(view):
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
