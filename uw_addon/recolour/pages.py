"""Texture pages on disk: decode and encode in their own format and depth, coverage, checks."""

from __future__ import annotations

import os
import stat
import struct

import numpy as np

from ..color import max_value
from ..deps import cv2 as _cv2
from ..io.images import ImageError, encode_image, read_image
from .options import RecolourError, RecolourOptions, TexturePage

# ---------------------------------------------------------------- pages

def exr_is_half(data: bytes) -> bool:
    """True when the EXR header's first channel is HALF (so we write HALF back)."""
    at = data.find(b"channels\x00chlist\x00")
    if at < 0:
        return False
    at += len(b"channels\x00chlist\x00") + 4
    name_end = data.find(b"\x00", at)
    return name_end > 0 and struct.unpack_from("<i", data, name_end + 1)[0] == 1


def decode_page(page: TexturePage) -> np.ndarray:
    cv2 = _cv2()
    if page.array is not None:
        return page.array.copy()
    if page.suffix == ".exr":
        os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # off by default in opencv-python
    if page.data is not None:
        image = cv2.imdecode(np.frombuffer(page.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise ImageError(f"{page.name}: packed data is not a readable image")
        return image
    return read_image(page.path)


def encode_page(page: TexturePage, image: np.ndarray, options: RecolourOptions):
    """The new bytes of a file or ``data`` page in its own format (None for an array page);
    an EXR keeps its original's HALF or FLOAT. Safe in a worker thread."""
    if page.array is not None:
        return None
    cv2 = _cv2()
    params = []
    if page.suffix in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, int(options.jpeg_quality)]
    elif page.suffix == ".exr":
        original = page.data if page.data is not None else _head(page.path)
        params = [cv2.IMWRITE_EXR_TYPE, cv2.IMWRITE_EXR_TYPE_HALF if exr_is_half(original) else cv2.IMWRITE_EXR_TYPE_FLOAT]
    return encode_image(page.path or f"{page.name}{page.suffix}", image, params)


def _head(path, size: int = 65536) -> bytes:
    with open(path, "rb") as f:
        return f.read(size)


def coverage_mask(page: TexturePage, height: int, width: int):
    cover = page.coverage
    if callable(cover):
        cover = cover(height, width)
    if cover is None:
        return None
    cover = np.ascontiguousarray(cover, bool)
    if cover.shape != (height, width):
        raise RecolourError(f"{page.name}: coverage mask is {cover.shape[::-1]}, image is {(width, height)}")
    return cover


def check_page(page: TexturePage) -> str | None:
    """Why a file page cannot be recoloured in place (None when it can)."""
    if page.path is None:
        return None
    if not page.path.is_file():
        return f"missing on disk: expected at {page.path}"
    if not os.access(page.path, os.R_OK):
        return "cannot be read (permission denied)"
    # Mode bits too: root may write anything, but a file marked read-only means "do not touch".
    no_write_bits = not page.path.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH)
    if no_write_bits or not os.access(page.path, os.W_OK):
        return "read-only: cannot be written in place"
    if not os.access(page.path.parent, os.W_OK):  # the new file is written beside it, then renamed
        return f"read-only folder {page.path.parent}: the texture cannot be replaced there"
    return None


def bands(height: int, rows: int):
    for start in range(0, height, rows):
        yield slice(start, min(height, start + rows))


def thumbnail(image: np.ndarray, size: int = 192) -> np.ndarray:
    """A small 8-bit BGR swatch of a page, for the picture."""
    cv2 = _cv2()
    h, w = image.shape[:2]
    scale = size / max(h, w)
    small = cv2.resize(image[..., :3] if image.ndim == 3 else image,
                       (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    if small.dtype != np.uint8:
        top = max_value(small.dtype)
        if small.dtype.kind == "f":  # linear light: a display curve for the swatch only
            small = np.clip(small, 0, 1) ** (1 / 2.2)
        small = np.clip(small.astype(np.float32) * (255.0 / top), 0, 255).astype(np.uint8)
    if small.ndim == 2:
        small = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
    return small
