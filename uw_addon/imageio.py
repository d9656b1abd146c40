"""Reading and writing images with OpenCV, with clear errors and atomic writes.

Images are numpy arrays in OpenCV order (grey, BGR or BGRA), of the file's own
depth (``IMREAD_UNCHANGED``: a 16-bit TIFF stays 16-bit). Unicode file names work
(``imdecode``/``imencode`` on bytes, because ``cv2.imread`` fails on non-ASCII
paths on Windows).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import exif as _exif
from .deps import cv2 as _cv2
from .fileio import atomic_path, atomic_write_bytes

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".exr"}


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
    if path.suffix.lower() in {".jpg", ".jpeg"} and not data.startswith(b"\xff\xd8"):
        raise ImageError(f"{path}: not a JPEG (no start-of-image marker; wrong extension or not an image)")
    if path.suffix.lower() in {".jpg", ".jpeg"} and not data.rstrip(b"\0").endswith(b"\xff\xd9"):
        # OpenCV decodes a truncated JPEG into a grey-padded image without a word.
        raise ImageError(f"{path}: truncated JPEG (no end-of-image marker)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise ImageError(f"{path}: not a readable image (unknown format or corrupt data)")
    return image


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

    ``IMREAD_UNCHANGED`` does not apply the orientation of a JPEG or PNG (measured:
    a JPEG with Orientation 6 decodes 640x480, not 480x640), so we apply it here,
    exactly as ``cv2.imread``'s default would; a TIFF comes out of OpenCV already
    turned. The kept EXIF says Orientation = 1: no viewer or reconstruction tool
    turns the picture a second time.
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
        # OpenCV's TIFF decoder turns the pixels itself, even with IMREAD_UNCHANGED
        # (measured, all 8 orientations, 8 and 16 bits); its JPEG and PNG decoders do not.
        if value != 1 and not _exif.is_tiff(data):
            image = _exif.apply_orientation(image, value)
        if block is not None:
            block = _exif.normalized(block, transposed=value >= 5)
    except (_exif.ExifError, ValueError, IndexError, struct.error) as error:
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


def encode_photo(path, image: np.ndarray, exif: bytes | None = None, params=None) -> bytes:
    """Encoded bytes for ``path``'s format with ``exif`` inserted (JPEG APP1, PNG eXIf, TIFF IFD0)."""
    return b"".join(_photo_parts(path, image, exif, params))


def write_photo(path, image: np.ndarray, exif: bytes | None = None, params=None) -> None:
    """Encode with EXIF and write atomically.

    No fsync (unlike :func:`write_image`): a batch of photos is re-creatable from
    its inputs, and an fsync per 24 MP photo costs more than the encode. The
    temp-file-then-rename still means nobody ever sees a half-written photo.
    """
    parts = _photo_parts(path, image, exif, params)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            for part in parts:
                f.write(part)
