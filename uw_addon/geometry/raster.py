"""Rasterising triangles onto texel grids, and splatting points into depth buffers.

One scan-line rasteriser serves two uses: :func:`coverage_mask` (which texels of a texture
page the mesh uses, for the recolouring's statistics) and :func:`rasterise_page` (which face,
at which barycentric coordinates, each texel of an atlas page shows, for painting it). A
texel counts when its centre is inside a triangle or on its edge, so triangles sharing an
edge leave no gap between them. It is vectorised over triangles: for a strip of rows, every
(triangle, row) pair gives one span of texel columns.

Coverage sums the spans into a difference array (np.add.at) whose running sum along each row
is the number of triangles covering a texel: counting, unlike cv2.fillPoly with many polygons
(even-odd rule), keeps overlapping UV islands covered. The mask is then eroded by 1-2 px so
the texels at chart borders (bled, filtered, half-covered) do not count in the statistics:
counting unused atlas background biases the grey-world estimate, even to the wrong sign
(docs/decisions/recolour-coverage-mask.md).

:func:`nearest_depth_grid` is the one z-buffer: texturing's visibility test and trimming's
camera support both splat points into it.
"""

from __future__ import annotations

import numpy as np

from ..deps import cv2 as _cv2

_EPS = 1e-7          # texel centres on an edge count as inside (shared edges leave no gaps)
_STRIP_ROWS = 256    # rows per strip: the difference array stays small (8K wide: 16 MiB)
_MAX_SPANS = 1 << 20  # (triangle, row) pairs computed at once (memory)


def udim_tile_at(uv_points: np.ndarray) -> np.ndarray:
    """UDIM tile number (1001 + u + 10 v, u and v floored) of each (N, 2) UV point."""
    u = np.floor(uv_points[:, 0]).astype(np.int64)
    v = np.floor(uv_points[:, 1]).astype(np.int64)
    return 1001 + u + 10 * v


def udim_tile(uv_triangles: np.ndarray) -> np.ndarray:
    """UDIM tile number of each triangle, from its centroid (:func:`udim_tile_at`)."""
    return udim_tile_at(uv_triangles.mean(axis=1))


def udim_offset(tile):
    """(column, row) of UDIM tile numbers (ints or an array): tile 1001 + c + 10 r spans
    u in [c, c + 1], v in [r, r + 1]."""
    offset = np.asarray(tile, np.int64) - 1001
    return offset % 10, offset // 10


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
        tris = tris - np.array(udim_offset(tile), np.float64)
    # Texel (row i, column j) has its centre at x = j, y = i here: u = (j + 0.5) / W, v = 1 - (i + 0.5) / H.
    x, y, first_row, last_row, _kept = _scan_setup(tris[..., 0] * width - 0.5, (1.0 - tris[..., 1]) * height - 0.5,
                                                   width, height)

    mask = np.zeros((height, width), np.uint8)
    # One difference buffer for all strips: fresh 16 MiB arrays per strip cost more in page faults
    # than the counting itself (measured: 0.8 s for two triangles on an 8K page).
    diff = np.zeros((min(height, _STRIP_ROWS), width + 1), np.int64)
    for top, bottom, parts in _strips(first_row, last_row, height):
        strip = diff[:bottom - top]
        strip.fill(0)
        for here, lo, rows_each in parts:
            _add_spans(strip.reshape(-1), x[here], y[here], lo, rows_each, top, width)
        np.cumsum(strip, axis=1, out=strip)  # texel (row, column): how many triangles cover it
        np.greater(strip[:, :width], 0, out=mask[top:bottom].view(bool))
    if erode_px > 0:
        mask = cv2.erode(mask, np.ones((3, 3), np.uint8), iterations=int(erode_px))
    return mask.view(bool)


def _scan_setup(x, y, width: int, height: int):
    """Triangles (T,3) in texel-centre coordinates (texel (row i, column j) centred at x = j,
    y = i), their vertices sorted top to bottom, with the rows each spans; degenerate and
    off-grid triangles dropped. Returns (x, y, first_row, last_row, kept triangle indices)."""
    order = np.argsort(y, axis=1)
    x, y = np.take_along_axis(x, order, axis=1), np.take_along_axis(y, order, axis=1)
    area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    first_row = np.ceil(y[:, 0] - _EPS)
    last_row = np.floor(y[:, 2] + _EPS)
    keep = (np.isfinite(area) & (area != 0) & (first_row <= last_row)
            & (last_row >= 0) & (first_row <= height - 1)
            & (x.max(axis=1) >= -_EPS) & (x.min(axis=1) <= width - 1 + _EPS))
    kept = np.flatnonzero(keep)
    first_row = np.clip(first_row[keep], 0, height - 1).astype(np.int64)
    last_row = np.clip(last_row[keep], 0, height - 1).astype(np.int64)
    return x[keep], y[keep], first_row, last_row, kept


def _strips(first_row, last_row, height: int):
    """Per strip of _STRIP_ROWS rows that any triangle reaches: (top, bottom, parts), each part
    (triangles, their first row in the strip, their number of rows in it) with at most about
    _MAX_SPANS (triangle, row) pairs (memory)."""
    for top in range(0, height, _STRIP_ROWS):
        bottom = min(height, top + _STRIP_ROWS)
        here = np.flatnonzero((first_row < bottom) & (last_row >= top))
        if len(here) == 0:
            continue
        lo = np.maximum(first_row[here], top)
        rows_each = np.minimum(last_row[here], bottom - 1) - lo + 1
        yield top, bottom, [(here[part], lo[part], rows_each[part]) for part in _parts(rows_each)]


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


def _spans(x, y, first_row, rows_each, width: int):
    """Every (triangle, row) pair's span of texel columns: (triangle, row, left, right), with
    left <= right, triangle-major (a later triangle's spans come later)."""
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
    return (which[good], row[good].astype(np.int64), left[good].astype(np.int64),
            right[good].astype(np.int64))


def _add_spans(diff, x, y, first_row, rows_each, top: int, width: int) -> None:
    """+1 at each span's first column, -1 after its last, in the strip's flat (row, column + 1) ``diff``."""
    _, row, left, right = _spans(x, y, first_row, rows_each, width)
    base = (row - top) * (width + 1)
    np.add.at(diff, base + left, 1)
    np.add.at(diff, base + right + 1, -1)


def rasterise_page(uv_pixels, faces, size: int):
    """Face index (or -1) and barycentric coordinates for every texel of one square page.

    ``uv_pixels`` are vertex positions in texel units (x right, y down, (0, 0) the page's
    corner: a texel's centre is at +0.5). Where faces overlap, the later face wins.
    """
    corners = np.asarray(uv_pixels, np.float64)[np.asarray(faces)] - 0.5  # (F,3,2), centres at integers
    face_id = np.full(size * size, -1, np.int64)
    bary = np.zeros((size * size, 3), np.float32)
    x, y, first_row, last_row, kept = _scan_setup(corners[..., 0], corners[..., 1], size, size)
    parts = [part for _top, _bottom, in_strip in _strips(first_row, last_row, size) for part in in_strip]
    for here, lo, rows_each in parts:
        which, row, left, right = _spans(x[here], y[here], lo, rows_each, size)
        lengths = right - left + 1
        owner = np.repeat(which, lengths)
        column = np.repeat(left, lengths) + (np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths,
                                                                                  lengths))
        row = np.repeat(row, lengths)
        face = kept[here[owner]]
        a, b, c = corners[face, 0], corners[face, 1], corners[face, 2]  # the face's own vertex order
        den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
        l0 = ((b[:, 1] - c[:, 1]) * (column - c[:, 0]) + (c[:, 0] - b[:, 0]) * (row - c[:, 1])) / den
        l1 = ((c[:, 1] - a[:, 1]) * (column - c[:, 0]) + (a[:, 0] - c[:, 0]) * (row - c[:, 1])) / den
        flat = row * size + column
        face_id[flat] = face
        bary[flat] = np.stack([l0, l1, 1 - l0 - l1], axis=1)
    return face_id, bary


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
