"""The sparse model seen from above: its points in their colours, the cameras' centres and the
directions they look in, as a picture (numpy and OpenCV; no Blender).

"Above" is the side of the points' least-spread axis the cameras are on: a survey's points
spread along the seabed or wall it photographs, and the photos are taken from one side of it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..deps import cv2 as _cv2
from ..geometry.camera import cameras_from_model
from ..io.colmap import read_model
from ..io.images import write_image

_BACKGROUND = (40, 40, 40)
_CAMERA = (0, 200, 255)   # BGR: amber
_PATH = (160, 160, 160)


def plan_axes(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(3,3) rows: the picture's right, its up (both along the points' spread) and the view's
    up (towards the cameras); right-handed, so the picture is not mirrored."""
    spread = points if len(points) >= 3 else np.vstack([points, centres])
    centred = spread - spread.mean(axis=0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)  # rows: most to least spread
    right, up = axes[0], axes[2]
    if len(centres) and float(np.mean((centres - spread.mean(axis=0)) @ up)) < 0:
        up = -up
    return np.stack([right, np.cross(up, right), up])


def top_view_picture(model, size: int = 800) -> np.ndarray:
    """8-bit BGR picture of a :class:`~uw_addon.io.colmap.Model` from above, ``size`` pixels on its
    longer side: points drawn lowest first (the highest one of a pixel is what shows), cameras as
    circles with a line along their viewing direction's horizontal part, joined in name order."""
    cv2 = _cv2()
    cameras = sorted(cameras_from_model(model), key=lambda camera: camera.name)
    centres = np.array([camera.centre for camera in cameras]).reshape(-1, 3)
    looks = np.array([camera.R[2] for camera in cameras]).reshape(-1, 3)  # +z of each camera, in the world
    xyz, rgb = model.points.xyz, model.points.rgb
    if len(xyz) + len(centres) == 0:
        raise ValueError("the model has neither points nor cameras")
    axes = plan_axes(xyz if len(xyz) else centres, centres)
    flat_points, flat_centres = xyz @ axes.T, centres @ axes.T
    # The frame: the points' bulk (a few stray points would shrink the rest) and every camera.
    bulk = np.percentile(flat_points[:, :2], [1, 99], axis=0) if len(xyz) else flat_centres[:2, :2]
    low = np.minimum(bulk[0], flat_centres[:, :2].min(axis=0)) if len(centres) else bulk[0]
    high = np.maximum(bulk[1], flat_centres[:, :2].max(axis=0)) if len(centres) else bulk[1]
    extent = np.maximum(high - low, 1e-9)
    low, extent = low - 0.05 * extent, extent * 1.1
    scale = (size - 1) / extent.max()
    width, height = (np.ceil(extent * scale).astype(int) + 1).clip(64, size)
    canvas = np.full((height, width, 3), _BACKGROUND, np.uint8)

    def pixels(flat):  # picture up = the plan's second axis
        u = (flat[:, 0] - low[0]) * scale
        v = (height - 1) - (flat[:, 1] - low[1]) * scale
        return np.stack([u, v], axis=1)

    if len(xyz):
        order = np.argsort(flat_points[:, 2])  # lowest first
        uv = pixels(flat_points[order]).round().astype(np.int64)
        colours = rgb[order][:, ::-1]
        for du, dv in ((0, 0), (1, 0), (0, 1), (1, 1)):  # 2x2 dots: visible at this size
            u, v = uv[:, 0] + du, uv[:, 1] + dv
            inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
            canvas[v[inside], u[inside]] = colours[inside]  # later (higher) points overwrite
    if len(centres):
        uv = pixels(flat_centres)
        cv2.polylines(canvas, [uv.round().astype(np.int32)], False, _PATH, 1, cv2.LINE_AA)
        arrow = 0.06 * max(width, height)
        ends = uv + np.stack([looks @ axes[0], -(looks @ axes[1])], axis=1) * arrow
        for start, end in zip(uv.round().astype(int), ends.round().astype(int)):
            cv2.line(canvas, tuple(start), tuple(end), _CAMERA, 2, cv2.LINE_AA)
            cv2.circle(canvas, tuple(start), 4, _CAMERA, -1, cv2.LINE_AA)
    legend = f"{len(xyz):,} points, {len(cameras)} cameras (lines: where each looks), seen from above"
    cv2.putText(canvas, legend, (8, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(canvas, legend, (8, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def write_top_view(model_dir, destination, size: int = 800) -> Path:
    """:func:`top_view_picture` of the model in ``model_dir``, written atomically; returns its path."""
    destination = Path(destination)
    write_image(destination, top_view_picture(read_model(model_dir), size))
    return destination
