"""Reading and writing images with OpenCV, with clear errors and atomic writes.

Images are numpy arrays in OpenCV order (grey, BGR or BGRA), of the file's own
depth (``IMREAD_UNCHANGED``: a 16-bit TIFF stays 16-bit). Unicode file names work
(``imdecode``/``imencode`` on bytes, because ``cv2.imread`` fails on non-ASCII
paths on Windows).
"""

from __future__ import annotations

import stat
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..deps import cv2 as _cv2
from . import exif as _exif
from .containers import (EOI, PNG_SIGNATURE, SOF_MARKERS, SOS, ContainerError, is_jpeg, is_tiff, jpeg_segments,
                         png_chunks, read_ifd, tiff_header)
from .files import atomic_path, atomic_write_bytes

# Photos, as COLMAP reconstructs them and the enhance stage writes them.
PHOTO_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}
# What the enhance stage reads: photos and linear EXR frames.
IMAGE_SUFFIXES = PHOTO_SUFFIXES | {".exr"}


class ImageError(Exception):
    """A file that cannot be read or written as an image; the message names it."""


def read_image(path, flags=None) -> np.ndarray:
    """Decode ``path``; ``flags`` default to IMREAD_UNCHANGED (keeps depth and alpha).

    Raises :class:`ImageError` with the file name and the reason for a missing,
    unreadable, empty, truncated or non-image file.
    """
    cv2 = _cv2()
    path = Path(path)
    if flags is None:
        flags = cv2.IMREAD_UNCHANGED
    return _decode(path, _read_bytes(path), flags)


def _read_bytes(path: Path) -> bytes:
    try:
        if not stat.S_ISREG(path.stat().st_mode) and not path.is_dir():
            # A pipe or a device would block the read (a batch that never ends).
            raise ImageError(f"{path}: not a regular file (a pipe or device), cannot read it as an image")
        return path.read_bytes()
    except FileNotFoundError:
        raise ImageError(f"{path}: no such file") from None
    except PermissionError:
        raise ImageError(f"{path}: permission denied (cannot read)") from None
    except IsADirectoryError:
        raise ImageError(f"{path}: is a folder, not an image") from None
    except OSError as error:
        raise ImageError(f"{path}: cannot read ({error.strerror or error})") from None


def _decode(path: Path, data: bytes, flags) -> np.ndarray:
    cv2 = _cv2()
    if not data:
        raise ImageError(f"{path}: empty file (0 bytes)")
    if path.suffix.lower() in {".jpg", ".jpeg"}:
        # OpenCV decodes a truncated JPEG into a grey-padded image without a word.
        jpeg_layout(data, path)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise ImageError(f"{path}: not a readable image (unknown format or corrupt data)")
    return image


# --- sizes and completeness from the file's structure, without decoding ---------------

def jpeg_layout(data, path) -> tuple:
    """``(width, height)`` of the first picture in a JPEG, once its end-of-image marker
    is found. Walks the segments and scans without decoding (:func:`.containers.jpeg_segments`:
    stray bytes between segments are skipped as libjpeg does); data after the marker
    (camera trailers, an appended MPF picture) is allowed. Raises :class:`ImageError`
    naming ``path`` for a missing start, a cut-off file (no end-of-image marker) or a
    broken marker structure."""
    # OpenCV takes a file for a JPEG only if a marker follows the SOI at once.
    if not data.startswith(b"\xff\xd8\xff"):
        raise ImageError(f"{path}: not a JPEG (no start-of-image marker; wrong extension or not an image)")
    size, scanned = None, False
    try:
        for code, start, end in jpeg_segments(data):
            if code == EOI:
                # libjpeg refuses a file without a frame or scan ("no image"), and so do we: it
                # also keeps random bytes after an SOI from passing, since strays are skipped.
                if size is None or not scanned:
                    raise ImageError(f"{path}: corrupt JPEG (no frame header or scan before the end-of-image marker)")
                return size
            if code in SOF_MARKERS and size is None:
                if end - start < 9:
                    raise ImageError(f"{path}: corrupt JPEG (short frame header)")
                height, width = struct.unpack_from(">HH", data, start + 5)
                if not width or not height:
                    raise ImageError(f"{path}: JPEG frame header gives a size of {width}x{height}")
                size = (width, height)
            if code == SOS:
                if size is None:
                    raise ImageError(f"{path}: corrupt JPEG (scan before the frame header)")
                scanned = True
    except ContainerError as error:
        if error.truncated:
            raise ImageError(f"{path}: truncated JPEG ({error})") from None
        raise ImageError(f"{path}: corrupt JPEG ({error})") from None
    raise AssertionError("jpeg_segments ends at EOI or raises")


def _png_size(data, path) -> tuple:
    """(width, height) of a PNG from IHDR, after walking its chunks to IEND."""
    if data[12:16] != b"IHDR" or len(data) < 33:
        raise ImageError(f"{path}: corrupt PNG (no IHDR chunk first)")
    width, height = struct.unpack_from(">II", data, 16)
    n, has_data = len(data), False
    for kind, start, end in png_chunks(data):
        if start + 12 > n:  # fewer bytes left than an empty chunk takes
            break
        if end > n:
            raise ImageError(f"{path}: truncated PNG (chunk {kind.decode('latin-1')!r} is cut off)")
        has_data |= kind == b"IDAT"
        if kind == b"IEND":
            if not has_data:
                raise ImageError(f"{path}: corrupt PNG (no image data)")
            return width, height
    raise ImageError(f"{path}: truncated PNG (cut off before the IEND chunk)")


def _tiff_size(data, path):
    """(width, height) of a classic TIFF's first picture from IFD0, after checking that
    its strips or tiles lie inside the file; None for what this does not parse (BigTIFF)."""
    if not is_tiff(data):
        return None
    n = len(data)
    try:
        order, ifd0 = tiff_header(data)
        entries, _ = read_ifd(data, ifd0, order)
    except ContainerError:
        raise ImageError(f"{path}: truncated or corrupt TIFF (IFD0 outside the file)") from None
    tags = {}
    for tag, kind, values, _, where, size in entries:
        if where + size > n:  # every tag's values must be in the file, not only ours
            raise ImageError(f"{path}: truncated TIFF (tag {tag} runs to byte {where + size}, "
                             f"the file has {n})")
        item = {3: "H", 4: "I"}.get(kind)
        if item is not None and tag in (256, 257, 273, 279, 324, 325):
            tags[tag] = struct.unpack_from(f"{order}{values}{item}", data, where)
    if 256 not in tags or 257 not in tags:
        raise ImageError(f"{path}: corrupt TIFF (no width or height in IFD0)")
    for offsets, counts in ((273, 279), (324, 325)):  # strips, tiles
        if offsets in tags and counts in tags:
            ends = [o + c for o, c in zip(tags[offsets], tags[counts])]
            if ends and max(ends) > n:
                raise ImageError(f"{path}: truncated TIFF (image data runs to byte {max(ends)}, "
                                 f"the file has {n})")
    return tags[256][0], tags[257][0]


def image_size(path) -> tuple:
    """``(width, height)`` of an image as stored (EXIF Orientation not applied), from
    its header, without decoding. JPEG, PNG and TIFF are checked for completeness
    (end-of-image marker, IEND, strips inside the file); other files are decoded.
    Raises :class:`ImageError` naming the file for an empty, truncated or non-image file.
    """
    cv2 = _cv2()
    path = Path(path)
    data = _read_bytes(path)
    if not data:
        raise ImageError(f"{path}: empty file (0 bytes)")
    if is_jpeg(data) or path.suffix.lower() in {".jpg", ".jpeg"}:
        return jpeg_layout(data, path)
    if data.startswith(PNG_SIGNATURE):
        return _png_size(data, path)
    size = _tiff_size(data, path)
    if size is not None:
        return size
    height, width = _decode(path, data, cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION).shape[:2]
    return width, height


def _encode(path, image: np.ndarray, params=None):
    """OpenCV's encoded buffer as a memoryview (no copy of the encoded bytes)."""
    cv2 = _cv2()
    suffix = Path(path).suffix.lower()
    ok, buffer = cv2.imencode(suffix, image, list(params or []))
    if not ok:
        raise ImageError(f"{path}: OpenCV could not encode a {image.dtype} image as {suffix}")
    return memoryview(buffer.reshape(-1))


def encode_image(path, image: np.ndarray, params=None) -> bytes:
    return bytes(_encode(path, image, params))


def write_image(path, image: np.ndarray, params=None) -> None:
    """Encode by the extension of ``path`` and write atomically (temp file, then rename)."""
    atomic_write_bytes(path, encode_image(path, image, params))


# --- photos: upright pixels and their EXIF --------------------------------------------

@dataclass
class Photo:
    """Upright pixels of a photo and what to carry over to the enhanced copy.

    ``exif`` is the source's EXIF block (TIFF structure) with Orientation already
    set to 1, or None; ``notes`` says what could not be kept (e.g. malformed EXIF).
    """

    image: np.ndarray
    exif: bytes | None
    orientation: int
    notes: tuple = ()


def read_photo(path) -> Photo:
    """Decode ``path`` keeping depth and alpha, turned upright by its EXIF Orientation.

    ``IMREAD_UNCHANGED`` does not apply the orientation of a JPEG or PNG, so it is applied
    here, exactly as ``cv2.imread``'s default would; a TIFF comes out of OpenCV already
    turned (see docs/decisions/exif-copy.md). The kept EXIF says Orientation = 1: no viewer
    or reconstruction tool turns the picture a second time.
    """
    cv2 = _cv2()
    path = Path(path)
    data = _read_bytes(path)
    image = _decode(path, data, cv2.IMREAD_UNCHANGED)
    notes = []
    block = None
    try:
        # A TIFF file is itself a TIFF structure: from_tiff keeps its descriptive
        # IFD0 tags (Orientation among them) and its Exif/GPS IFDs.
        block = _exif.from_file_bytes(data)
        value = _exif.orientation(block)
        # OpenCV's TIFF decoder turns the pixels itself, even with IMREAD_UNCHANGED;
        # its JPEG and PNG decoders do not.
        if value != 1 and not is_tiff(data):
            image = _exif.apply_orientation(image, value)
        if block is not None:
            block = _exif.normalized(block, transposed=value >= 5)
    except (ValueError, IndexError, struct.error) as error:  # ContainerError is a ValueError
        notes.append(f"EXIF dropped (malformed: {error})")
        block, value = None, 1
    return Photo(image=image, exif=block, orientation=value, notes=tuple(notes))


def _photo_parts(path, image: np.ndarray, exif: bytes | None, params) -> list:
    """The encoded file as pieces to write one after the other (EXIF added without
    copying the encoded buffer: a 24 MP JPEG is several MB)."""
    data = _encode(path, image, params)
    if exif:
        suffix = Path(path).suffix.lower()
        if suffix in {".jpg", ".jpeg"}:
            return _exif.jpeg_parts(data, exif)
        if suffix == ".png":
            return _exif.png_parts(data, exif)
        if suffix in {".tif", ".tiff"}:
            return _exif.tiff_parts(data, exif)
    return [data]


def write_photo(path, image: np.ndarray, exif: bytes | None = None, params=None) -> None:
    """Encode with EXIF and write atomically (temp file, then rename).

    No fsync, unlike :func:`write_image`: a batch of photos can be made again from its inputs.
    """
    parts = _photo_parts(path, image, exif, params)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            for part in parts:
                f.write(part)


# What header_size reads first: a camera's EXIF segment, thumbnail included, fits (at most 64 KiB).
_HEADER_READ = 1 << 16


def header_size(path) -> tuple[int, int] | None:
    """(width, height) from the header of a JPEG or PNG only; None if unknown.

    For hundreds of photos at import: unlike :func:`image_size` it reads the first 64 KiB
    (more only while the JPEG's frame header lies beyond them) and checks nothing else."""
    try:
        with open(path, "rb") as f:
            head = f.read(32)
            if head.startswith(PNG_SIGNATURE) and head[12:16] == b"IHDR":
                return struct.unpack(">II", head[16:24])
            if not is_jpeg(head):
                return None
            head += f.read(_HEADER_READ - len(head))
            while True:
                try:
                    for code, start, end in jpeg_segments(head):
                        if code in SOF_MARKERS:
                            height, width = struct.unpack_from(">xHH", head, start + 4)
                            return width, height
                        if code == SOS:
                            return None
                    return None
                except ContainerError as error:
                    more = f.read(len(head)) if error.truncated else b""
                    if not more:
                        return None
                    head += more
    except (OSError, struct.error):
        return None
