"""The enhancement at a glance: before/after and the L histograms with the OTSU threshold (the Adams paper's figure 4)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import color
from ..deps import cv2 as _cv2
from ..io.images import read_photo, write_image
from .adams import _u8, adams_enhance
from .options import EnhanceOptions

# --- the picture: before/after and the luminance histograms -----------------------------

def preview_picture(path, options: EnhanceOptions | None = None, width: int = 1600) -> np.ndarray:
    """Before/after side by side above the L histogram before (blue) and after CLAHE (red),
    with the OTSU threshold (yellow), as in the Adams paper's figure 4. 8-bit BGR."""
    cv2 = _cv2()
    options = options or EnhanceOptions()
    before = read_photo(path).image
    steps = adams_enhance(before, options)
    pair = [_display_bgr(before), _display_bgr(steps.image)]
    half = max(width // 2, 64)
    scale = half / pair[0].shape[1]
    pair = [cv2.resize(p, (half, max(int(round(p.shape[0] * scale)), 1)), interpolation=cv2.INTER_AREA)
            for p in pair]
    top = np.hstack(pair)
    plot = _histogram_plot(steps.l_before, steps.l_after, steps.threshold, top.shape[1], 320)
    for text, x in (("original", 10), (f"enhanced ({options.tile}x{options.tile}, clip {options.clip_limit:g})",
                                       half + 10)):
        cv2.putText(top, text, (x, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(top, text, (x, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 1, cv2.LINE_AA)
    return np.vstack([top, plot])


def _display_bgr(image: np.ndarray) -> np.ndarray:
    cv2 = _cv2()
    if image.dtype != np.uint8:
        image = _u8(image.astype(np.float32) * np.float32(255.0 / color.max_value(image.dtype)))
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return np.ascontiguousarray(image[:, :, :3])


def _histogram_plot(before, after, threshold, width, height) -> np.ndarray:
    cv2 = _cv2()
    plot = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 50, width - 20, 20, height - 40
    hists = [cv2.calcHist([im], [0], None, [256], [0, 256]).ravel() for im in (before, after)]
    peak = max(h.max() for h in hists) or 1.0
    xs = left + np.arange(256) * (right - left) / 255.0
    for hist, colour in zip(hists, ((200, 80, 0), (0, 0, 220))):  # blue before, red after
        ys = bottom - hist / peak * (bottom - top)
        points = np.stack([xs, ys], axis=1).round().astype(np.int32)
        cv2.polylines(plot, [points], False, colour, 2, cv2.LINE_AA)
    if threshold is not None:
        x = int(round(left + threshold * (right - left) / 255.0))
        cv2.line(plot, (x, top), (x, bottom), (0, 200, 255), 2)  # yellow OTSU line
        cv2.putText(plot, f"OTSU {threshold:.0f}", (x + 5, top + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (0, 140, 200), 1, cv2.LINE_AA)
    cv2.rectangle(plot, (left, top), (right, bottom), (0, 0, 0), 1)
    for value in (0, 64, 128, 192, 255):
        x = int(round(left + value * (right - left) / 255.0))
        cv2.putText(plot, str(value), (x - 10, bottom + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(plot, "L before (blue), after CLAHE (red)", (left + 10, height - 5),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return plot


def write_preview(path, destination, options: EnhanceOptions | None = None) -> Path:
    """:func:`preview_picture` written atomically as a PNG; returns its path."""
    destination = Path(destination)
    write_image(destination, preview_picture(path, options))
    return destination


def before_after_files(before_path, after_path, width: int = 960) -> np.ndarray:
    """Two photo files side by side (original left, enhanced right), ``width`` pixels across:
    the picture for a method :func:`preview_picture` does not redo (it redoes Adams'). 8-bit BGR."""
    cv2 = _cv2()
    half = max(width // 2, 64)
    pair = []
    for path in (before_path, after_path):
        image = _display_bgr(read_photo(path).image)
        height = max(int(round(image.shape[0] * half / image.shape[1])), 1)
        pair.append(cv2.resize(image, (half, height), interpolation=cv2.INTER_AREA))
    height = min(p.shape[0] for p in pair)
    return np.hstack([p[:height] for p in pair])
