"""Colour-space conversions and the grey-world shift, shared by the local and global stages.

Two LAB forms, as OpenCV defines them (``cvtColor`` refuses 16-bit input):
- float32 LAB from float RGB in 0..1: L in 0..100, a and b signed, neutral at 0;
- 8-bit LAB: L scaled to 0..255, a and b offset by 128 (neutral = 128).
OpenCV images are BGR (or BGRA); these functions take and return OpenCV order.
"""

from __future__ import annotations

import numpy as np

from .deps import cv2 as _cv2


def max_value(dtype) -> float:
    """Full-scale value of an integer image type (1.0 for floats)."""
    dtype = np.dtype(dtype)
    return float(np.iinfo(dtype).max) if dtype.kind in "ui" else 1.0


def bgr_to_lab_float(bgr: np.ndarray) -> np.ndarray:
    """BGR of any depth (uint8, uint16, float in 0..1) to float32 LAB (L 0..100, a/b signed)."""
    cv2 = _cv2()
    scale = 1.0 / max_value(bgr.dtype)
    rgb01 = bgr.astype(np.float32) * np.float32(scale) if bgr.dtype != np.float32 or scale != 1.0 else bgr
    return cv2.cvtColor(rgb01, cv2.COLOR_BGR2LAB)


def lab_float_to_bgr(lab: np.ndarray, dtype) -> np.ndarray:
    """float32 LAB back to BGR of ``dtype`` (rounded and clipped for integer types)."""
    cv2 = _cv2()
    bgr = cv2.cvtColor(lab.astype(np.float32, copy=False), cv2.COLOR_LAB2BGR)
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return bgr.astype(dtype, copy=False)
    top = max_value(dtype)
    return np.clip(np.rint(bgr * np.float32(top)), 0, top).astype(dtype)


def masked_mean(channel: np.ndarray, mask: np.ndarray | None) -> tuple[float, int]:
    """(mean, count) of ``channel`` where ``mask`` is true (everywhere when None)."""
    if mask is None:
        return float(channel.mean(dtype=np.float64)), int(channel.size)
    count = int(np.count_nonzero(mask))
    if count == 0:
        return float("nan"), 0
    total = float(channel[mask.astype(bool, copy=False)].sum(dtype=np.float64))
    return total / count, count


def grey_world_shift(mean_a: float, mean_b: float, strength: float = 1.0) -> tuple[float, float]:
    """The (da, db) that moves a cast (mean_a, mean_b) in float LAB towards neutral (0, 0)."""
    return -strength * mean_a, -strength * mean_b
