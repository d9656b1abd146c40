"""The COLMAP model in memory: camera models, cameras, images, points, rigs, frames; the
cross-file checks and the pose composition both readers share."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


# model id -> (name, number of params, focal indexes, principal point indexes)
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3, (0,), (1, 2)),
    1: ("PINHOLE", 4, (0, 1), (2, 3)),
    2: ("SIMPLE_RADIAL", 4, (0,), (1, 2)),
    3: ("RADIAL", 5, (0,), (1, 2)),
    4: ("OPENCV", 8, (0, 1), (2, 3)),
    5: ("OPENCV_FISHEYE", 8, (0, 1), (2, 3)),
    6: ("FULL_OPENCV", 12, (0, 1), (2, 3)),
    7: ("FOV", 5, (0, 1), (2, 3)),
    8: ("SIMPLE_RADIAL_FISHEYE", 4, (0,), (1, 2)),
    9: ("RADIAL_FISHEYE", 5, (0,), (1, 2)),
    10: ("THIN_PRISM_FISHEYE", 12, (0, 1), (2, 3)),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16, (0, 1), (2, 3)),
    12: ("SIMPLE_DIVISION", 4, (0,), (1, 2)),
    13: ("DIVISION", 5, (0, 1), (2, 3)),
    14: ("SIMPLE_FISHEYE", 3, (0,), (1, 2)),
    15: ("FISHEYE", 4, (0, 1), (2, 3)),
    16: ("EUCM", 6, (0, 1), (2, 3)),
    17: ("EQUIRECTANGULAR", 2, (), ()),
}


MODEL_IDS = {name: model_id for model_id, (name, *_rest) in CAMERA_MODELS.items()}


# Models whose extra parameters are all zero for a distortion-free lens.
PINHOLE_MODELS = {"SIMPLE_PINHOLE", "PINHOLE"}


FISHEYE_MODELS = {"OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "THIN_PRISM_FISHEYE",
                  "RAD_TAN_THIN_PRISM_FISHEYE", "SIMPLE_FISHEYE", "FISHEYE", "FOV", "EUCM"}


SENSOR_TYPES = {0: "CAMERA", 1: "IMU"}


SENSOR_TYPE_IDS = {name: number for number, name in SENSOR_TYPES.items()}


INVALID_POINT3D_ID = 2**64 - 1


MODEL_FILES = ("cameras", "images", "points3D")


RIG_FILES = ("rigs", "frames")


class ModelError(Exception):
    """A COLMAP model file that cannot be read; the message names the file."""


@dataclass
class Camera:
    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    @property
    def focal(self) -> tuple[float, float]:
        idx = CAMERA_MODELS[MODEL_IDS[self.model]][2]
        return (float(self.params[idx[0]]), float(self.params[idx[-1]]))

    @property
    def principal_point(self) -> tuple[float, float]:
        idx = CAMERA_MODELS[MODEL_IDS[self.model]][3]
        return (float(self.params[idx[0]]), float(self.params[idx[1]]))

    @property
    def distortion(self) -> np.ndarray:
        """The parameters beyond focal length and principal point."""
        _name, _count, focal, pp = CAMERA_MODELS[MODEL_IDS[self.model]]
        return self.params[len(focal) + len(pp):]


@dataclass
class Image:
    image_id: int
    qvec: np.ndarray  # w, x, y, z (cam_from_world rotation)
    tvec: np.ndarray  # cam_from_world translation
    camera_id: int
    name: str
    num_points2D: int = 0
    frame_id: int | None = None

    @property
    def rotation(self) -> np.ndarray:
        return quaternion_to_matrix(self.qvec)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates: -R^T t."""
        return -self.rotation.T @ self.tvec


@dataclass
class Points:
    ids: np.ndarray           # (N,) uint64
    xyz: np.ndarray           # (N,3) float64
    rgb: np.ndarray           # (N,3) uint8
    error: np.ndarray         # (N,) float64, mean reprojection error in pixels
    track_length: np.ndarray  # (N,) int64

    def __len__(self):
        return len(self.ids)


@dataclass
class Rig:
    rig_id: int
    ref_sensor: tuple | None  # (type name, sensor id)
    # (type name, sensor id) -> (qvec, tvec) sensor_from_rig, or None (unknown pose)
    sensors: dict = field(default_factory=dict)


@dataclass
class Frame:
    frame_id: int
    rig_id: int
    qvec: np.ndarray  # rig_from_world
    tvec: np.ndarray
    data_ids: list = field(default_factory=list)  # (type name, sensor id, data id)


@dataclass
class Model:
    path: Path
    format: str  # "bin" or "txt"
    cameras: dict
    images: dict
    points: Points
    rigs: dict = field(default_factory=dict)
    frames: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)


def quaternion_to_matrix(qvec) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion, COLMAP's order (normalised first, as COLMAP does).

    SciPy's :class:`~scipy.spatial.transform.Rotation` takes (x, y, z, w)."""
    from scipy.spatial.transform import Rotation  # lazy: heavy (scipy), not needed by --help
    w, x, y, z = np.asarray(qvec, np.float64)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def _check(model: Model) -> None:
    """Cross-file consistency; resolves image poses through frames (as COLMAP does)."""
    ext = model.format
    images_file = model.path / f"images.{ext}"
    if not model.images:
        raise ModelError(f"{images_file}: the model has no registered images (an empty model)")
    for image in model.images.values():
        if image.camera_id not in model.cameras:
            raise ModelError(f"{images_file}: image {image.image_id} ({image.name}) refers to camera "
                             f"{image.camera_id}, which cameras.{ext} does not have")
    if len(model.points) == 0:
        model.warnings.append(f"{model.path / f'points3D.{ext}'}: the model has no 3D points")
    if model.frames:
        _poses_from_frames(model)


def _poses_from_frames(model: Model) -> None:
    ext = model.format
    frames_file = model.path / f"frames.{ext}"
    owner = {}
    for frame in model.frames.values():
        if frame.rig_id not in model.rigs:
            raise ModelError(f"{frames_file}: frame {frame.frame_id} refers to rig {frame.rig_id}, "
                             f"which rigs.{ext} does not have")
        for sensor_type, sensor_id, data_id in frame.data_ids:
            if sensor_type == "CAMERA":
                owner[data_id] = (frame, sensor_id)
    mismatched = []
    for image in model.images.values():
        if image.image_id not in owner:
            raise ModelError(f"{frames_file}: image {image.image_id} ({image.name}) belongs to no frame")
        frame, sensor_id = owner[image.image_id]
        rig = model.rigs[frame.rig_id]
        sensor = ("CAMERA", sensor_id)
        if sensor == rig.ref_sensor:
            q, t = frame.qvec, frame.tvec
        elif sensor in rig.sensors and rig.sensors[sensor] is not None:
            q, t = _compose(rig.sensors[sensor], (frame.qvec, frame.tvec))
        else:
            raise ModelError(f"{model.path / f'rigs.{ext}'}: rig {rig.rig_id} has no pose for camera "
                             f"{sensor_id} of image {image.image_id} ({image.name})")
        if not _same_pose((q, t), (image.qvec, image.tvec)):
            mismatched.append(image.name)
        image.qvec, image.tvec, image.frame_id = np.asarray(q), np.asarray(t), frame.frame_id
    if mismatched:
        model.warnings.append(
            f"{model.path / f'images.{ext}'}: the stored pose of {len(mismatched)} image(s) "
            f"(e.g. {mismatched[0]}) differs from frames.{ext}; used the frame poses, as COLMAP does")


def _compose(a, b):
    """(qvec, tvec) of a∘b for rigid transforms given as (qvec, tvec)."""
    ra, rb = quaternion_to_matrix(a[0]), quaternion_to_matrix(b[0])
    r = ra @ rb
    return matrix_to_quaternion(r), ra @ b[1] + a[1]


def matrix_to_quaternion(r) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix, w >= 0 (SciPy's conversion is stable at 180 degrees)."""
    from scipy.spatial.transform import Rotation  # lazy: heavy (scipy), not needed by --help
    x, y, z, w = Rotation.from_matrix(np.asarray(r, np.float64)).as_quat()
    q = np.array([w, x, y, z])
    return -q if q[0] < 0 else q


def _same_pose(a, b, tol=1e-6) -> bool:
    ra, rb = quaternion_to_matrix(a[0]), quaternion_to_matrix(b[0])
    scale = max(1.0, float(np.linalg.norm(a[1])))
    return np.abs(ra - rb).max() < tol and np.abs(np.asarray(a[1]) - b[1]).max() < tol * scale


def _check_camera(path, where, camera_id, model_id, width, height, params):
    if model_id not in CAMERA_MODELS:
        raise ModelError(f"{path}: {where}: camera {camera_id} has an unknown camera model "
                         f"{model_id!r} (known: {', '.join(MODEL_IDS)})")
    name, count, *_ = CAMERA_MODELS[model_id]
    if len(params) != count:
        raise ModelError(f"{path}: {where}: camera {camera_id} ({name}) has {len(params)} parameters, "
                         f"{name} needs {count}")
    if width <= 0 or height <= 0:
        raise ModelError(f"{path}: {where}: camera {camera_id} has an invalid size {width}x{height}")
    if not np.all(np.isfinite(params)):
        raise ModelError(f"{path}: {where}: camera {camera_id} has non-finite parameters")
    return Camera(int(camera_id), name, int(width), int(height), np.asarray(params, np.float64))


def _add_image(images, path, where, image_id, qvec, tvec, camera_id, name, num_points2D):
    if image_id in images:
        raise ModelError(f"{path}: {where}: image id {image_id} appears twice")
    qvec, tvec = np.asarray(qvec, np.float64), np.asarray(tvec, np.float64)
    if not (np.all(np.isfinite(qvec)) and np.all(np.isfinite(tvec))) or np.linalg.norm(qvec) < 1e-12:
        raise ModelError(f"{path}: {where}: image {image_id} ({name}) has an invalid pose")
    if not name:
        raise ModelError(f"{path}: {where}: image {image_id} has an empty name")
    images[image_id] = Image(int(image_id), qvec, tvec, int(camera_id), name, int(num_points2D))


def _check_points(path, points: Points) -> None:
    if len(points) and not np.all(np.isfinite(points.xyz)):
        bad = int(np.nonzero(~np.all(np.isfinite(points.xyz), axis=1))[0][0])
        raise ModelError(f"{path}: point {points.ids[bad]} has non-finite coordinates")
    if len(np.unique(points.ids)) != len(points):
        raise ModelError(f"{path}: some point ids appear twice")


def _sensor_type(path, value) -> str:
    if isinstance(value, str):
        if value not in SENSOR_TYPE_IDS:
            raise ModelError(f"{path}: unknown sensor type {value!r}")
        return value
    if value not in SENSOR_TYPES:
        raise ModelError(f"{path}: unknown sensor type {value}")
    return SENSOR_TYPES[value]
