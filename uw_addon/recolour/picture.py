"""The recolouring at a glance: before/after swatches of each page and the a/b histograms, as a PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..deps import cv2 as _cv2
from ..io.images import write_image

_SWATCH = 192
_PLOT_W, _PLOT_H = 2 * _SWATCH + 16, 150


def _text(canvas, text, x, y, scale=0.45, colour=(230, 230, 230)):
    cv2 = _cv2()
    cv2.putText(canvas, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _plot(canvas, top, title, before, after):
    """Histograms over -128..127 (before red-ish, after green), neutral marked at 0."""
    cv2 = _cv2()
    x0, w, h = 8, _PLOT_W - 16, _PLOT_H - 28
    y0 = top + 20
    cv2.rectangle(canvas, (x0, y0), (x0 + w, y0 + h), (70, 70, 70), 1)
    peak = max(before.max(), after.max(), 1.0)
    xs = x0 + np.arange(256) * w / 255.0
    for hist, colour in ((before, (80, 80, 255)), (after, (80, 220, 80))):
        ys = y0 + h - hist / peak * (h - 2)
        cv2.polylines(canvas, [np.stack([xs, ys], 1).astype(np.int32)], False, colour, 1, cv2.LINE_AA)
    neutral = int(round(x0 + 128 * w / 255.0))
    cv2.line(canvas, (neutral, y0), (neutral, y0 + h), (200, 200, 200), 1)
    _text(canvas, title, x0, top + 14)


def draw_picture(path, pages, swatches, bins_before, bins_after, result) -> Path:
    """Write the PNG; ``swatches[k]`` = (before, after) 8-bit BGR thumbnails of page k."""
    rows = []
    for k, page in enumerate(pages):
        before, after = swatches[k]
        tile = np.full((_SWATCH + 24, _PLOT_W, 3), 30, np.uint8)
        for column, swatch in enumerate((before, after)):
            h, w = swatch.shape[:2]
            x = 4 + column * (_SWATCH + 8)
            tile[20:20 + h, x:x + w] = swatch
        stats = result.pages[k]
        _text(tile, f"{page.name}  a,b {stats.mean_ab[0]:+.1f},{stats.mean_ab[1]:+.1f}"
                    f" -> {stats.mean_ab_after[0]:+.1f},{stats.mean_ab_after[1]:+.1f}", 4, 14, 0.4)
        rows.append(tile)
    plots = np.full((2 * _PLOT_H + 24, _PLOT_W, 3), 30, np.uint8)
    _text(plots, f"cast {result.cast_before[0]:+.2f},{result.cast_before[1]:+.2f}  shift "
                 f"{result.shift[0]:+.2f},{result.shift[1]:+.2f}  after "
                 f"{result.cast_after[0]:+.2f},{result.cast_after[1]:+.2f}", 8, 16, 0.4)
    _plot(plots, 22, "a (green - red): before red, after green", bins_before.hist_a, bins_after.hist_a)
    _plot(plots, 22 + _PLOT_H, "b (blue - yellow): before red, after green", bins_before.hist_b, bins_after.hist_b)
    rows.append(plots)
    path = Path(path)
    write_image(path, np.concatenate(rows, axis=0))
    return path
