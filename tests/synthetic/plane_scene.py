"""A textured plane z = 0 with a known colour at every point, and what a pinhole camera sees of it."""

import numpy as np


def surface_colour(x, y):
    """The ground truth: a smooth colour pattern on the plane z = 0 (BGR, 0..255)."""
    return np.stack([128 + 90 * np.sin(2.1 * x), 128 + 90 * np.cos(1.7 * y),
                     128 + 60 * np.sin(1.3 * (x + y))], axis=-1)


def render_plane_photo(camera_K, R, t, width, height):
    """What a pinhole camera sees of the plane: back-project each pixel centre to z = 0."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays_cam = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], axis=-1) @ np.linalg.inv(camera_K).T
    rays = rays_cam @ R  # to world (R is cam_from_world)
    centre = -R.T @ t
    s = -centre[2] / rays[..., 2]
    points = centre + rays * s[..., None]
    return np.clip(np.rint(surface_colour(points[..., 0], points[..., 1])), 0, 255).astype(np.uint8)


def look_at(centre, target):
    forward = target - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])  # rows: camera x (right), y (down), z (forward)
    return R, -R @ centre
