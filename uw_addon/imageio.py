"""Reading and writing images with OpenCV, with clear errors and atomic writes.

Images are numpy arrays in OpenCV order (grey, BGR or BGRA), of the file's own
depth (``IMREAD_UNCHANGED``: a 16-bit TIFF stays 16-bit). Unicode file names work
(``imdecode``/``imencode`` on bytes, because ``cv2.imread`` fails on non-ASCII
paths on Windows).
"""

from __future__ import annotations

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


def encode_image(path, image: np.ndarray, params=None) -> bytes:
    cv2 = _cv2()
    suffix = Path(path).suffix.lower()
    ok, buffer = cv2.imencode(suffix, image, list(params or []))
    if not ok:
        raise ImageError(f"{path}: OpenCV could not encode a {image.dtype} image as {suffix}")
    return buffer.tobytes()


def write_image(path, image: np.ndarray, params=None) -> None:
    """Encode by the extension of ``path`` and write atomically (temp file, then rename)."""
    atomic_write_bytes(path, encode_image(path, image, params))


# --- photos: upright pixels and their EXIF --------------------------------------------

@dataclass
class Photo:
    """Upright pixels of a photo and what to carry over to the enhanced copy.

    ``exif`` is the source's EXIF block (TIFF structure) with Orientation already
    set to 1, or None; ``notes`` says what could not be kept (e.g. TIFF metadata).
    """

    image: np.ndarray
    exif: bytes | None
    orientation: int
    notes: tuple = ()


def read_photo(path) -> Photo:
    """Decode ``path`` keeping depth and alpha, turned upright by its EXIF Orientation.

    ``IMREAD_UNCHANGED`` does not apply the orientation (measured: a JPEG with
    Orientation 6 decodes 640x480, not 480x640), so we apply it here, exactly as
    ``cv2.imread``'s default would, and the kept EXIF says Orientation = 1: no
    viewer or reconstruction tool turns the picture a second time.
    """
    cv2 = _cv2()
    path = Path(path)
    data = _read_bytes(path)
    image = _decode(path, data, cv2.IMREAD_UNCHANGED)
    suffix = path.suffix.lower()
    notes = []
    block = None
    try:
        if suffix in {".tif", ".tiff"}:
            # A TIFF file is itself a TIFF structure: its IFD0 holds Orientation.
            value = _exif.orientation(data)
            notes.append("TIFF output keeps no EXIF/TIFF tags (OpenCV cannot write them)")
        else:
            block = _exif.from_file_bytes(data)
            value = _exif.orientation(block)
        if value != 1:
            image = _exif.apply_orientation(image, value)
        if block is not None:
            block = _exif.normalized(block, transposed=value >= 5)
    except (_exif.ExifError, ValueError, IndexError) as error:
        notes.append(f"EXIF dropped (malformed: {error})")
        block, value = None, 1
    return Photo(image=image, exif=block, orientation=value, notes=tuple(notes))


def encode_photo(path, image: np.ndarray, exif: bytes | None = None, params=None) -> bytes:
    """Encoded bytes for ``path``'s format with ``exif`` inserted (JPEG APP1, PNG eXIf)."""
    data = encode_image(path, image, params)
    if exif:
        suffix = Path(path).suffix.lower()
        if suffix in {".jpg", ".jpeg"}:
            data = _exif.into_jpeg(data, exif)
        elif suffix == ".png":
            data = _exif.into_png(data, exif)
    return data


def write_photo(path, image: np.ndarray, exif: bytes | None = None, params=None) -> None:
    """Encode with EXIF and write atomically.

    No fsync (unlike :func:`write_image`): a batch of photos is re-creatable from
    its inputs, and an fsync per 24 MP photo costs more than the encode. The
    temp-file-then-rename still means nobody ever sees a half-written photo.
    """
    data = encode_photo(path, image, exif, params)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
