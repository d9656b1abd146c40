"""Which texels of a texture page the mesh actually uses.

UV triangles are rasterised into a coverage mask, then eroded by 1-2 px so the
texels at chart borders (bled, filtered, half-covered) do not count in the
statistics. NOTES.md: counting unused atlas background biases the grey-world
estimate, even to the wrong sign.
"""

from __future__ import annotations

import numpy as np

from .deps import cv2 as _cv2

_SHIFT = 4  # fixed-point bits for sub-pixel vertex positions in cv2.fillConvexPoly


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
    0..1 square. Each triangle is filled on its own (cv2.fillPoly with many
    polygons uses the even-odd rule: overlapping UV islands would cancel out).
    """
    cv2 = _cv2()
    mask = np.zeros((height, width), np.uint8)
    tris = np.asarray(uv_triangles, dtype=np.float64).reshape(-1, 3, 2)
    if tile is not None and len(tris):
        tris = tris[udim_tile(tris) == tile]
        offset = np.array([(tile - 1001) % 10, (tile - 1001) // 10], np.float64)
        tris = tris - offset
    if len(tris) == 0:
        return mask.astype(bool)
    # Texel (row i, column j) has its centre at u = (j + 0.5) / W, v = 1 - (i + 0.5) / H.
    x = tris[..., 0] * width - 0.5
    y = (1.0 - tris[..., 1]) * height - 0.5
    points = np.rint(np.stack([x, y], axis=-1) * (1 << _SHIFT)).astype(np.int32)
    inside = np.all((points[..., 0] > -(width << _SHIFT)) & (points[..., 0] < (2 * width) << _SHIFT)
                    & (points[..., 1] > -(height << _SHIFT)) & (points[..., 1] < (2 * height) << _SHIFT),
                    axis=1)
    for triangle in points[inside]:
        cv2.fillConvexPoly(mask, triangle, 1, lineType=cv2.LINE_8, shift=_SHIFT)
    if erode_px > 0:
        mask = cv2.erode(mask, np.ones((3, 3), np.uint8), iterations=int(erode_px))
    return mask.astype(bool)
