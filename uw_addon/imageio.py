"""Reading and writing images with OpenCV, with clear errors and atomic writes.

Images are numpy arrays in OpenCV order (grey, BGR or BGRA), of the file's own
depth (``IMREAD_UNCHANGED``: a 16-bit TIFF stays 16-bit). Unicode file names work
(``imdecode``/``imencode`` on bytes, because ``cv2.imread`` fails on non-ASCII
paths on Windows).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .deps import cv2 as _cv2
from .fileio import atomic_write_bytes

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
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ImageError(f"{path}: no such file") from None
    except PermissionError:
        raise ImageError(f"{path}: permission denied (cannot read)") from None
    except IsADirectoryError:
        raise ImageError(f"{path}: is a folder, not an image") from None
    except OSError as error:
        raise ImageError(f"{path}: cannot read ({error.strerror or error})") from None
    if not data:
        raise ImageError(f"{path}: empty file (0 bytes)")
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
