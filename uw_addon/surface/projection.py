"""Photos seen from the mesh: projection in OpenCV's pixel convention, a coarse z-buffer per
camera, bilinear sampling, and the decoded photos kept between passes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..deps import cv2 as _cv2
from ..geometry.camera import Camera
from ..geometry.raster import nearest_depth_grid
from ..io.images import read_image


def centred_pixels(camera: Camera, points):
    """Pixels with (0, 0) at the first pixel's centre, as ``cv2.remap`` samples them, and depths."""
    pixels, depth = camera.project(points)
    return pixels - 0.5, depth


def visibility_buffer(camera: Camera, surface_points, scale: float):
    """Nearest depth per (coarse) pixel, from points splatted into the camera."""
    w, h = max(1, int(camera.width * scale)), max(1, int(camera.height * scale))
    pixels, depth = camera.project(surface_points)
    zimg = nearest_depth_grid(pixels, depth, w, h, 1.0 / scale).astype(np.float32)
    # Fill the gaps between splats with the nearest surface in a small neighbourhood.
    cv2 = _cv2()
    finite = np.isfinite(zimg)
    big = np.float32(np.nanmax(zimg[finite]) * 10 if finite.any() else 1e9)
    zimg[~finite] = big
    zimg = -cv2.dilate(-zimg, np.ones((3, 3), np.uint8))  # keeps the nearest (min) depth
    zimg = np.minimum(zimg, cv2.erode(zimg, np.ones((3, 3), np.uint8)))
    return zimg, big


def visible_in_buffer(zimg, scale: float, pixels, depth, tolerance: float) -> np.ndarray:
    """Which points (pixels in OpenCV's convention) are no farther than the z-buffer's nearest
    surface by more than ``tolerance`` (relative); points outside the buffer are not."""
    h, w = zimg.shape
    px = np.floor((pixels[:, 0] + 0.5) * scale).astype(np.int64)
    py = np.floor((pixels[:, 1] + 0.5) * scale).astype(np.int64)
    inside = (depth > 0) & (px >= 0) & (px < w) & (py >= 0) & (py < h)
    visible = np.zeros(len(depth), bool)
    visible[inside] = depth[inside] <= zimg[py[inside], px[inside]] * (1 + tolerance)
    return visible


def sample_bilinear(image, pixels, row: int = 4096):
    """Bilinear samples of ``image`` at (N,2) pixel positions (``cv2.remap`` in rows:
    it refuses maps of 32,767 or more rows)."""
    cv2 = _cv2()
    n = len(pixels)
    padded = np.zeros((-(-n // row) * row, 2), np.float32)
    padded[:n] = pixels
    sampled = cv2.remap(image, padded.reshape(-1, row, 2), None, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
    return sampled.reshape(len(padded), -1)[:n]


class PhotoCache:
    """Decoded photos, least recently used dropped first once over ``budget`` bytes.
    ``reader`` decodes one (path -> BGR uint8)."""

    def __init__(self, budget: int, reader=None):
        self.budget, self.photos, self.bytes = budget, {}, 0
        self.reader = reader or (lambda path: read_image(path, _cv2().IMREAD_COLOR))

    def get(self, path: Path) -> np.ndarray:
        photo = self.photos.pop(path, None)
        if photo is None:
            photo = self.reader(path)
            self.bytes += photo.nbytes
        self.photos[path] = photo  # now the most recent
        while len(self.photos) > 1 and self.bytes > self.budget:
            self.bytes -= self.photos.pop(next(iter(self.photos))).nbytes
        return photo
