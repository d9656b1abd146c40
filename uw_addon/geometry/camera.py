"""One pinhole camera type for every stage: intrinsics, pose, projection, centre.

COLMAP's conventions throughout: the pose maps world to camera, ``x_cam = R @ X + t``,
with +z forward, +x right and +y down; a pixel position ``(u, v) = (K @ x_cam) / z`` has
(0, 0) at the top-left CORNER of the first pixel, so that pixel's centre is (0.5, 0.5).
OpenCV's sampling functions (``cv2.remap``) put the first pixel's centre at (0, 0): use
:meth:`Camera.project` and subtract 0.5 there.

Only the pinhole part of a COLMAP camera is kept (focal lengths and principal point);
a model with lens distortion should be undistorted first (``dense/`` holds such a model).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class Camera:
    K: np.ndarray          # (3,3) intrinsics, pixels
    R: np.ndarray          # (3,3) world to camera
    t: np.ndarray          # (3,)
    width: int
    height: int
    name: str = ""         # the image's name in the model
    image_path: Path | None = None  # its photo, where one was found

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def centre(self) -> np.ndarray:
        """The camera's position in the world."""
        return -self.R.T @ self.t

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """(N,3) world points in the camera's frame."""
        return np.asarray(points, np.float64) @ self.R.T + self.t

    def project(self, points: np.ndarray):
        """(pixels (N,2) in COLMAP's convention, depths (N,)) of world points; pixels of points
        at or behind the camera are not finite or meaningless: check ``depth > 0``."""
        cam = self.to_camera(points)
        depth = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = cam @ self.K.T
            pixels = uvw[:, :2] / uvw[:, 2:3]
        return pixels, depth

    def inside(self, pixels: np.ndarray, depth: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Which projections fall in the image (``margin`` pixels in from its edges), in front."""
        return ((depth > 0) & (pixels[:, 0] >= margin) & (pixels[:, 1] >= margin)
                & (pixels[:, 0] < self.width - margin) & (pixels[:, 1] < self.height - margin))


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def cameras_from_model(model, images_dir=None) -> list:
    """A :class:`Camera` per registered image of a :class:`~uw_addon.io.colmap.Model` (the pinhole
    part of its camera). With ``images_dir``, only the images whose photo is there, with
    ``image_path`` set."""
    cameras = []
    for image in model.images.values():
        camera = model.cameras[image.camera_id]
        (fx, fy), (cx, cy) = camera.focal, camera.principal_point
        path = None
        if images_dir is not None:
            path = Path(images_dir) / image.name
            if not path.is_file():
                continue
        cameras.append(Camera(intrinsics(fx, fy, cx, cy), np.asarray(image.rotation, np.float64),
                              np.asarray(image.tvec, np.float64), int(camera.width), int(camera.height),
                              image.name, path))
    return cameras


def between(a: Camera, b: Camera, t: float = 0.5) -> Camera:
    """A camera ``t`` of the way from ``a`` to ``b``: centres lerped, rotations slerped (the
    shorter arc), ``a``'s intrinsics and size. For a view of the scene from between two photos."""
    from scipy.spatial.transform import Rotation, Slerp  # lazy: heavy (scipy), not needed by --help
    rotation = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([a.R, b.R])))([t]).as_matrix()[0]
    centre = (1.0 - t) * a.centre + t * b.centre
    return Camera(a.K.copy(), rotation, -rotation @ centre, a.width, a.height, f"between {a.name} and {b.name}")


def neighbouring_pair(cameras: list) -> tuple:
    """Two neighbouring cameras near the middle of the survey: the middle one by name (photos of
    a survey are named in the order they were taken) and the other camera whose centre is nearest it."""
    if len(cameras) < 2:
        raise ValueError(f"{len(cameras)} camera(s): two are needed for a view between photos")
    ordered = sorted(cameras, key=lambda camera: camera.name)
    middle = ordered[len(ordered) // 2]
    others = [camera for camera in ordered if camera is not middle]
    nearest = min(others, key=lambda camera: float(np.linalg.norm(camera.centre - middle.centre)))
    return middle, nearest
