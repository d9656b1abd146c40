"""Which texels of a texture page the mesh actually uses.

UV triangles are rasterised into a coverage mask (a texel counts when its centre
is inside a triangle), then eroded by 1-2 px so the texels at chart borders (bled,
filtered, half-covered) do not count in the statistics. Counting unused atlas
background biases the grey-world estimate, even to the wrong sign: with 60% coverage and a
true cast of (a*, b*) = (-13, -20), black background measured (-8, -12) and OpenMVS's
orange background (+10, +14).

The rasteriser is vectorised over triangles: for a strip of rows, every
(triangle, row) pair gives one span of texel columns, and the spans are summed
into a difference array (np.add.at) whose running sum along each row is the
number of triangles covering a texel. Counting, unlike cv2.fillPoly with many
polygons (even-odd rule), keeps overlapping UV islands covered.
"""

from __future__ import annotations

import numpy as np

from ..deps import cv2 as _cv2

_EPS = 1e-7          # texel centres on an edge count as inside (shared edges leave no gaps)
_STRIP_ROWS = 256    # rows per strip: the difference array stays small (8K wide: 16 MiB)
_MAX_SPANS = 1 << 20  # (triangle, row) pairs computed at once (memory)


def udim_tile(uv_triangles: np.ndarray) -> np.ndarray:
    """UDIM tile number (1001 + u + 10 v) of each triangle, from its centroid."""
    centre = uv_triangles.mean(axis=1)
    u = np.floor(centre[:, 0]).astype(np.int64)
    v = np.floor(centre[:, 1]).astype(np.int64)
    return 1001 + u + 10 * v


def coverage_mask(uv_triangles: np.ndarray, width: int, height: int, erode_px: int = 1,
                  tile: int | None = None) -> np.ndarray:
    """Bool (height, width) mask of the texels covered by ``uv_triangles`` (T, 3, 2).

    UVs are Blender's: (0, 0) is the bottom-left corner of the image. With
    ``tile`` (a UDIM number) only triangles of that tile are drawn, in its local
    0..1 square.
    """
    cv2 = _cv2()
    tris = np.asarray(uv_triangles, dtype=np.float64).reshape(-1, 3, 2)
    if tile is not None and len(tris):
        tris = tris[udim_tile(tris) == tile]
        tris = tris - np.array([(tile - 1001) % 10, (tile - 1001) // 10], np.float64)
    # Texel (row i, column j) has its centre at x = j, y = i here: u = (j + 0.5) / W, v = 1 - (i + 0.5) / H.
    x = tris[..., 0] * width - 0.5
    y = (1.0 - tris[..., 1]) * height - 0.5
    # Vertices sorted top to bottom: every row crosses the long edge 0-2 and one of 0-1 / 1-2.
    order = np.argsort(y, axis=1)
    x, y = np.take_along_axis(x, order, axis=1), np.take_along_axis(y, order, axis=1)
    area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    first_row = np.ceil(y[:, 0] - _EPS)
    last_row = np.floor(y[:, 2] + _EPS)
    keep = (np.isfinite(area) & (area != 0) & (first_row <= last_row)
            & (last_row >= 0) & (first_row <= height - 1)
            & (x.max(axis=1) >= -_EPS) & (x.min(axis=1) <= width - 1 + _EPS))
    x, y = x[keep], y[keep]
    first_row = np.clip(first_row[keep], 0, height - 1).astype(np.int64)
    last_row = np.clip(last_row[keep], 0, height - 1).astype(np.int64)

    mask = np.zeros((height, width), np.uint8)
    # One difference buffer for all strips: fresh 16 MiB arrays per strip cost more in page faults
    # than the counting itself (measured: 0.8 s for two triangles on an 8K page).
    diff = np.zeros((min(height, _STRIP_ROWS), width + 1), np.int64)
    for top in range(0, height, _STRIP_ROWS):
        bottom = min(height, top + _STRIP_ROWS)
        here = np.flatnonzero((first_row < bottom) & (last_row >= top))
        if len(here) == 0:
            continue
        lo = np.maximum(first_row[here], top)
        rows_each = np.minimum(last_row[here], bottom - 1) - lo + 1
        strip = diff[:bottom - top]
        strip.fill(0)
        for part in _parts(rows_each):
            _add_spans(strip.reshape(-1), x[here[part]], y[here[part]], lo[part], rows_each[part], top, width)
        np.cumsum(strip, axis=1, out=strip)  # texel (row, column): how many triangles cover it
        np.greater(strip[:, :width], 0, out=mask[top:bottom].view(bool))
    if erode_px > 0:
        mask = cv2.erode(mask, np.ones((3, 3), np.uint8), iterations=int(erode_px))
    return mask.view(bool)


def _parts(rows_each: np.ndarray):
    """Slices of triangles with at most about _MAX_SPANS (triangle, row) pairs each."""
    ends = np.cumsum(rows_each)
    start = 0
    while start < len(rows_each):
        base = ends[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(ends, base + _MAX_SPANS, side="right")))
        yield slice(start, stop)
        start = stop


def _slope(x, y, a: int, b: int) -> np.ndarray:
    """dx/dy of edge a-b (0 for a horizontal edge: then only its end point is used)."""
    dy = y[:, b] - y[:, a]
    return np.divide(x[:, b] - x[:, a], dy, out=np.zeros_like(dy), where=dy != 0)


def _add_spans(diff, x, y, first_row, rows_each, top: int, width: int) -> None:
    """+1 at each span's first column, -1 after its last, in the strip's flat (row, column + 1) ``diff``."""
    which = np.repeat(np.arange(len(rows_each)), rows_each)
    offset = np.arange(len(which)) - np.repeat(np.cumsum(rows_each) - rows_each, rows_each)
    row = (first_row[which] + offset).astype(np.float64)
    long_x = x[which, 0] + (row - y[which, 0]) * _slope(x, y, 0, 2)[which]
    upper = row < y[which, 1]
    short_x = np.where(upper, x[which, 0] + (row - y[which, 0]) * _slope(x, y, 0, 1)[which],
                       x[which, 1] + (row - y[which, 1]) * _slope(x, y, 1, 2)[which])
    left = np.maximum(np.ceil(np.minimum(long_x, short_x) - _EPS), 0)
    right = np.minimum(np.floor(np.maximum(long_x, short_x) + _EPS), width - 1)
    good = left <= right
    base = (row[good].astype(np.int64) - top) * (width + 1)
    np.add.at(diff, base + left[good].astype(np.int64), 1)
    np.add.at(diff, base + right[good].astype(np.int64) + 1, -1)


# ---------------------------------------------------------------- depth buffers

def nearest_depth_grid(pixels: np.ndarray, depth: np.ndarray, grid_width: int, grid_height: int,
                       cell: float) -> np.ndarray:
    """The z-buffer of a point splat: per cell of ``cell`` x ``cell`` pixels, the nearest ``depth``
    among the points whose pixel (COLMAP's convention: (0, 0) the first pixel's corner) falls in
    it; ``inf`` where none does. (grid_height, grid_width) float64.

    One sort by cell then depth, each cell's first entry kept: much faster than
    ``np.minimum.at`` over millions of points."""
    gx = np.floor(pixels[:, 0] / cell)
    gy = np.floor(pixels[:, 1] / cell)
    ok = (depth > 0) & (gx >= 0) & (gx < grid_width) & (gy >= 0) & (gy < grid_height)
    cells = gy[ok].astype(np.int64) * grid_width + gx[ok].astype(np.int64)
    z = depth[ok]
    grid = np.full(grid_width * grid_height, np.inf)
    order = np.lexsort((z, cells))
    first = np.flatnonzero(np.diff(cells[order], prepend=-1) != 0)
    grid[cells[order][first]] = z[order][first]
    return grid.reshape(grid_height, grid_width)
