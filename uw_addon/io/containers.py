"""The structure of JPEG, PNG and TIFF files, read without decoding: segments, chunks, IFDs.

The EXIF code and the image checks both walk files through here, so a file has one
structure whoever reads it. The JPEG walk is libjpeg's (what OpenCV decodes with): a
file OpenCV reads walks to its end here too. Inputs may be ``bytes`` or a ``memoryview``
(an encoded buffer is walked without a copy).
"""

from __future__ import annotations

import re
import struct
from typing import NamedTuple

SOI, EOI, SOS = 0xD8, 0xD9, 0xDA
APP0, APP1 = 0xE0, 0xE1
# Frame headers (SOF0..SOF15 but DHT C4, JPG C8, DAC CC) carry the picture's size.
SOF_MARKERS = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TIFF_LITTLE, TIFF_BIG = b"II*\x00", b"MM\x00*"
# Bytes per value of each TIFF 6.0 field type (BYTE, ASCII, SHORT, LONG, RATIONAL, ...).
TIFF_TYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8, 13: 4}

_FF = re.compile(rb"\xff")  # re, not .find: a memoryview has no .find
# In entropy-coded data 0xFF is followed by 0x00 (stuffing) or a restart marker;
# anything else (but more 0xFF fill) is the next real marker.
_MARKER_IN_SCAN = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")


class ContainerError(ValueError):
    """A file whose structure is broken; ``truncated`` when it is cut off."""

    def __init__(self, message: str, truncated: bool = False):
        super().__init__(message)
        self.truncated = truncated


# --- JPEG -----------------------------------------------------------------------------

class Segment(NamedTuple):
    """One JPEG marker segment, ``data[start:end]``; its payload starts at ``start + 4``."""
    marker: int
    start: int  # the 0xFF before the marker code
    end: int    # after the bytes its length counts (``start + 2`` for a marker without one)


def is_jpeg(data) -> bool:
    return data[:2] == b"\xff\xd8"


def jpeg_segments(data):
    """Each marker segment of a JPEG after its SOI, in file order, up to and including EOI.

    As libjpeg reads: bytes between segments are skipped up to the next 0xFF (libjpeg
    only warns "extraneous bytes before marker"), fill bytes and a stuffed FF 00 there
    are passed over, and after a start of scan its entropy-coded data is skipped to
    the next marker. Data after EOI is not read. A caller that needs only the header
    stops at SOS, and the scan is never searched.

    Raises :class:`ContainerError` as the walk reaches the fault: no SOI, a marker
    libjpeg does not know, a bad segment length, or (``truncated``) a file that ends
    before its EOI.
    """
    if not is_jpeg(data):
        raise ContainerError("no start-of-image marker")
    n, pos = len(data), 2
    while True:
        while True:
            found = _FF.search(data, pos)
            if found is None:
                raise _cut_off()
            pos = found.start()
            while pos < n and data[pos] == 0xFF:  # fill bytes may precede a marker
                pos += 1
            if pos >= n:
                raise _cut_off()
            code = data[pos]
            pos += 1
            if code != 0x00:  # a stuffed FF 00 outside a scan: libjpeg discards it too
                break
        start = pos - 2
        if code == EOI:
            yield Segment(code, start, pos)
            return
        if code == 0x01 or 0xD0 <= code <= 0xD7:  # TEM and restart markers: no length
            yield Segment(code, start, pos)
            continue
        if code < 0xC0:  # libjpeg stops with "unsupported marker"
            raise ContainerError(f"unknown marker 0xff{code:02x} at byte {start}")
        if pos + 2 > n:
            raise _cut_off()
        length = (data[pos] << 8) | data[pos + 1]
        if length < 2 or code == SOI:
            raise ContainerError(f"bad segment at byte {start}")
        end = pos + length
        if end > n:
            raise _cut_off()
        yield Segment(code, start, end)
        pos = end
        if code == SOS:
            found = _MARKER_IN_SCAN.search(data, pos)
            if found is None:
                raise _cut_off()
            pos = found.start()


def _cut_off() -> ContainerError:
    return ContainerError("cut off before the end-of-image marker", truncated=True)


# --- PNG ------------------------------------------------------------------------------

class Chunk(NamedTuple):
    """One PNG chunk, ``data[start:end]`` (length, type, data, CRC); ``end`` may lie past the data."""
    kind: bytes
    start: int
    end: int


def png_chunks(data):
    """Each chunk of a PNG, up to and including IEND; nothing when the signature is not there.

    Stops when fewer bytes are left than a chunk's length and type take; a chunk that
    runs past the data is still given (``end > len(data)``), for the caller to judge.
    """
    if data[:8] != PNG_SIGNATURE:
        return
    pos = 8
    while pos + 8 <= len(data):
        length = struct.unpack_from(">I", data, pos)[0]
        kind = bytes(data[pos + 4:pos + 8])
        yield Chunk(kind, pos, pos + 12 + length)
        if kind == b"IEND":
            return
        pos += 12 + length


# --- TIFF -----------------------------------------------------------------------------

class IfdEntry(NamedTuple):
    """One entry of a TIFF IFD: its value is ``data[value_at:value_at + size]``."""
    tag: int
    type: int
    count: int
    at: int        # where the 12-byte entry starts (its value-or-offset field is at ``at + 8``)
    value_at: int  # the field itself when the value fits in 4 bytes, else where it points
    size: int      # bytes of the value (0 for a type TIFF 6.0 does not define)


def is_tiff(data) -> bool:
    """A classic TIFF structure (a TIFF file, or an EXIF block)."""
    return bytes(data[:4]) in (TIFF_LITTLE, TIFF_BIG)


def tiff_header(data) -> tuple:
    """(byte order for ``struct``, offset of IFD0) of a classic TIFF structure.

    Raises :class:`ContainerError` for BigTIFF, anything else that is not a TIFF
    structure, or a header cut off before the IFD0 offset.
    """
    magic = bytes(data[:4])
    if magic in (b"II+\x00", b"MM\x00+"):
        raise ContainerError("BigTIFF is not supported")
    if magic not in (TIFF_LITTLE, TIFF_BIG):
        raise ContainerError("not a TIFF structure")
    if len(data) < 8:
        raise ContainerError("TIFF header cut off", truncated=True)
    order = "<" if magic == TIFF_LITTLE else ">"
    return order, struct.unpack_from(order + "I", data, 4)[0]


def read_ifd(data, offset: int, order: str) -> tuple:
    """(entries, offset of the next IFD or 0) of the IFD at ``offset``.

    Only the IFD itself is checked (its count, entries and next-IFD offset inside the
    data, after the header): whether each value lies inside is the caller's call
    (``entry.value_at + entry.size <= len(data)``). Raises :class:`ContainerError`
    (``truncated``) otherwise.
    """
    if offset < 8 or offset + 2 > len(data):
        raise ContainerError("IFD offset outside the data", truncated=True)
    end = offset + 2 + 12 * struct.unpack_from(order + "H", data, offset)[0]
    if end + 4 > len(data):
        raise ContainerError("IFD runs past the end of the data", truncated=True)
    entries = []
    for at in range(offset + 2, end, 12):
        tag, kind, count, pointer = struct.unpack_from(order + "HHII", data, at)
        size = TIFF_TYPE_SIZES.get(kind, 0) * count
        entries.append(IfdEntry(tag, kind, count, at, at + 8 if size <= 4 else pointer, size))
    return entries, struct.unpack_from(order + "I", data, end)[0]
