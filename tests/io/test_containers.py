"""The JPEG, PNG and TIFF walkers of ``io.containers`` on files written by OpenCV and on byte
strings built here by hand from the specifications (JPEG: ITU-T T.81 annex B; TIFF 6.0
section 2), cut-off files included."""

import struct

import cv2
import numpy as np
import pytest

from uw_addon.io.containers import (EOI, SOF_MARKERS, SOS, ContainerError, jpeg_segments, png_chunks, read_ifd,
                                    tiff_header)


def picture(height=37, width=53):
    rows, cols = np.mgrid[0:height, 0:width]
    return np.dstack([rows * 5 % 256, cols * 3 % 256, (rows + cols) % 256]).astype(np.uint8)


def opencv_file(suffix, image, params=()):
    ok, buffer = cv2.imencode(suffix, image, list(params))
    assert ok
    return buffer.tobytes()


@pytest.mark.parametrize("params, scans", [([], 1), ([cv2.IMWRITE_JPEG_PROGRESSIVE, 1], None),
                                           ([cv2.IMWRITE_JPEG_RST_INTERVAL, 1], 1)])
def test_an_opencv_jpeg_walks_from_its_header_to_its_end(params, scans):
    data = opencv_file(".jpg", picture(), params)
    segments = list(jpeg_segments(data))
    assert segments[0].start == 2 and segments[-1] == (EOI, len(data) - 2, len(data))
    for before, after in zip(segments, segments[1:]):
        assert after.start >= before.end  # in file order, none overlapping
        assert data[after.start] == 0xFF and data[after.start + 1] == after.marker
    frames = [s for s in segments if s.marker in SOF_MARKERS]
    assert len(frames) == 1
    height, width = struct.unpack_from(">HH", data, frames[0].start + 5)
    assert (width, height) == (53, 37)
    found = sum(s.marker == SOS for s in segments)
    assert found == scans if scans else found > 1  # a progressive JPEG has several scans
    # Restart markers lie inside the entropy-coded data: never taken for segments.
    assert not any(0xD0 <= s.marker <= 0xD7 for s in segments)


def hand_built_jpeg() -> bytes:
    """SOI, a comment, stray bytes with a stuffed FF 00, fill bytes, a frame header, a scan whose
    data holds FF 00 and a restart marker, EOI, then a trailer (T.81 B.1.1.2, B.1.1.5, F.1.2.3)."""
    comment = b"\xff\xfe" + struct.pack(">H", 2 + 5) + b"hello"
    frame = b"\xff\xc0" + struct.pack(">HBHHB", 2 + 6 + 3, 8, 16, 24, 1) + b"\x01\x11\x00"
    scan = b"\xff\xda" + struct.pack(">HB", 2 + 1 + 2 + 3, 1) + b"\x01\x00" + b"\x00\x3f\x00"
    entropy = b"\x12\xff\x00\x34\xff\xd3\x56"
    return (b"\xff\xd8" + comment + b"\x12\x34\xff\x00" + b"\xff" + frame + scan + entropy
            + b"\xff\xd9" + b"trailer \xff\xd8")


def test_a_hand_built_jpeg_gives_each_segment_at_its_byte():
    data = hand_built_jpeg()
    frame_at = 2 + 9 + 4 + 1  # after SOI, the comment, the strays and one fill byte
    scan_at = frame_at + 13
    eoi_at = scan_at + 10 + 7
    assert list(jpeg_segments(data)) == [(0xFE, 2, 11), (0xC0, frame_at, frame_at + 13),
                                         (SOS, scan_at, scan_at + 10), (EOI, eoi_at, eoi_at + 2)]


def test_a_cut_off_or_broken_jpeg_raises_where_the_walk_reaches_it():
    data = hand_built_jpeg()
    eoi_at = data.index(b"\xff\xd9")
    for cut in (1 + 2, 9, 20, eoi_at, eoi_at + 1):  # in a length, a segment, the scan, the EOI
        with pytest.raises(ContainerError) as caught:
            list(jpeg_segments(data[:cut]))
        assert caught.value.truncated, cut
    # A header segment before the cut is still given: a caller that stops early never sees it.
    assert next(iter(jpeg_segments(data[:20]))) == (0xFE, 2, 11)
    with pytest.raises(ContainerError, match="unknown marker 0xff05 at byte 2") as caught:
        list(jpeg_segments(b"\xff\xd8\xff\x05\x00\x04ab" + data[2:]))
    assert not caught.value.truncated
    with pytest.raises(ContainerError, match="bad segment at byte 2"):
        list(jpeg_segments(b"\xff\xd8\xff\xfe\x00\x01" + data[2:]))  # a length below its own 2 bytes
    with pytest.raises(ContainerError, match="no start-of-image"):
        list(jpeg_segments(b"\x00" + data))


def test_an_opencv_png_walks_to_its_iend_and_a_cut_one_runs_past_the_data():
    data = opencv_file(".png", picture())
    chunks = list(png_chunks(data))
    assert chunks[0].kind == b"IHDR" and chunks[-1] == (b"IEND", len(data) - 12, len(data))
    assert struct.unpack_from(">II", data, chunks[0].start + 8) == (53, 37)
    assert b"IDAT" in [c.kind for c in chunks]
    cut = list(png_chunks(data[:-20]))
    assert cut[-1].kind != b"IEND" and cut[-1].end > len(data) - 20
    assert list(png_chunks(b"not a png")) == []


@pytest.mark.parametrize("depth", [np.uint8, np.uint16])
def test_an_opencv_tiff_ifd0_gives_its_size_and_strips_inside_the_file(depth):
    image = picture().astype(depth)
    data = opencv_file(".tif", image)
    order, ifd0 = tiff_header(data)
    entries, next_ifd = read_ifd(data, ifd0, order)
    assert next_ifd == 0
    tags = {e.tag: e for e in entries}

    def values(tag):
        e = tags[tag]
        code = {3: "H", 4: "I"}[e.type]
        assert e.size == e.count * struct.calcsize(code)
        return struct.unpack_from(f"{order}{e.count}{code}", data, e.value_at)

    assert values(256) == (53,) and values(257) == (37,)  # ImageWidth, ImageLength
    assert values(258) == (8 * np.dtype(depth).itemsize,) * 3  # BitsPerSample
    strips = [o + c for o, c in zip(values(273), values(279))]  # StripOffsets + StripByteCounts
    assert max(strips) <= len(data)


def hand_built_tiff() -> bytes:
    """A big-endian TIFF structure: header, IFD0 at 8 with a SHORT value in its entry and a
    RATIONAL one after the IFD (TIFF 6.0: values of more than 4 bytes are pointed at)."""
    entries = struct.pack(">HHIHH", 0x0112, 3, 1, 6, 0) + struct.pack(">HHII", 0x011A, 5, 1, 8 + 2 + 24 + 4)
    return b"MM\x00*" + struct.pack(">I", 8) + struct.pack(">H", 2) + entries + struct.pack(">I", 0) \
        + struct.pack(">II", 72, 1)


def test_a_hand_built_tiff_ifd_gives_inline_and_pointed_values():
    data = hand_built_tiff()
    order, ifd0 = tiff_header(data)
    assert (order, ifd0) == (">", 8)
    entries, next_ifd = read_ifd(data, ifd0, order)
    assert next_ifd == 0
    assert entries == [(0x0112, 3, 1, 10, 18, 2), (0x011A, 5, 1, 22, 38, 8)]
    assert struct.unpack_from(">H", data, 18) == (6,) and struct.unpack_from(">II", data, 38) == (72, 1)


def test_a_cut_off_or_foreign_tiff_raises():
    data = hand_built_tiff()
    entries, _ = read_ifd(data[:-8], 8, ">")  # the pointed-at value cut off: the caller's check
    assert entries[1].value_at + entries[1].size > len(data) - 8
    for cut in (9, 8 + 2 + 12, 8 + 2 + 24 + 2):  # in the count, the entries, the next-IFD offset
        with pytest.raises(ContainerError) as caught:
            read_ifd(data[:cut], 8, ">")
        assert caught.value.truncated, cut
    with pytest.raises(ContainerError, match="outside"):
        read_ifd(data, 4, ">")  # an IFD inside the header
    with pytest.raises(ContainerError) as caught:
        tiff_header(data[:6])
    assert caught.value.truncated
    with pytest.raises(ContainerError, match="BigTIFF"):
        tiff_header(b"II+\x00" + bytes(12))
    with pytest.raises(ContainerError, match="not a TIFF"):
        tiff_header(b"GIF89a")
