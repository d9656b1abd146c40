"""Reading COLMAP sparse models (binary and text) with numpy only.

Reads ``cameras``, ``images`` and ``points3D`` and, for models written by
COLMAP >= 3.12, ``rigs`` and ``frames``. Validation is strict: any problem raises
:class:`ModelError` with the file and the line (text) or byte offset (binary).

Image poses follow COLMAP: when rigs and frames are present, an image's
``cam_from_world`` is its frame's ``rig_from_world`` composed with the camera's
``sensor_from_rig``; the pose stored in ``images.*`` is only cross-checked.
Points2D are not kept (the importer needs counts only): ``images.bin`` skips them
by their fixed size, ``points3D.bin`` skips tracks by their length.

Why not pycolmap's own reader: the import runs inside Blender's process, where a crash
of native code loses the user's session, and pycolmap is loaded only in child processes
(``reconstruct``, ``dense``); and for speed: 1M points are read by this module in 0.42 s
against 0.63 s for ``pycolmap.Reconstruction`` (bench/bench_import.py).
"""

from __future__ import annotations

import struct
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
    from scipy.spatial.transform import Rotation
    w, x, y, z = np.asarray(qvec, np.float64)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def model_format(folder) -> str | None:
    """"bin" or "txt" when ``folder`` holds all three model files of one format, else None."""
    folder = Path(folder)
    for ext in ("bin", "txt"):
        if all((folder / f"{name}.{ext}").is_file() for name in MODEL_FILES):
            return ext
    return None


def looks_like_model(folder) -> bool:
    folder = Path(folder)
    return any((folder / f"{name}.{ext}").is_file() for name in MODEL_FILES for ext in ("bin", "txt"))


def read_model(folder, progress=None) -> Model:
    """Read the COLMAP model in ``folder`` (binary preferred when both are complete)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ModelError(f"{folder}: no such folder")
    ext = model_format(folder)
    if ext is None:
        found = sorted(p.name for p in folder.iterdir()
                       if p.stem in MODEL_FILES + RIG_FILES and p.suffix in (".bin", ".txt"))
        if not found:
            raise ModelError(f"{folder}: no COLMAP model here (cameras, images and points3D .bin or .txt)")
        for ext in ("bin", "txt"):
            missing = [f"{name}.{ext}" for name in MODEL_FILES if not (folder / f"{name}.{ext}").is_file()]
            if len(missing) < len(MODEL_FILES):
                raise ModelError(f"{folder}: incomplete COLMAP model: {', '.join(missing)} missing "
                                 f"(found {', '.join(found)})")
    has_rigs = [(folder / f"{name}.{ext}").is_file() for name in RIG_FILES]
    if any(has_rigs) and not all(has_rigs):
        present, absent = (RIG_FILES if has_rigs[0] else RIG_FILES[::-1])
        raise ModelError(f"{folder / f'{present}.{ext}'}: present but {absent}.{ext} is missing "
                         "(COLMAP >= 3.12 models need both)")
    step = progress.sub if progress is not None else (lambda a, b: None)
    readers = _BINARY if ext == "bin" else _TEXT
    cameras = readers["cameras"](folder / f"cameras.{ext}")
    rigs, frames = {}, {}
    if all(has_rigs):
        rigs = readers["rigs"](folder / f"rigs.{ext}")
        frames = readers["frames"](folder / f"frames.{ext}")
    if progress is not None:
        progress.update(0.05, "reading images")
    images = readers["images"](folder / f"images.{ext}")
    if progress is not None:
        progress.update(0.3, "reading points")
    points = readers["points3D"](folder / f"points3D.{ext}", step(0.3, 1.0))
    model = Model(folder, ext, cameras, images, points, rigs, frames)
    _check(model)
    return model


# ----------------------------------------------------------------------------- checks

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
    return _matrix_to_quaternion(r), ra @ b[1] + a[1]


def _matrix_to_quaternion(r) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix, w >= 0 (SciPy's conversion is stable at 180 degrees)."""
    from scipy.spatial.transform import Rotation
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


# ----------------------------------------------------------------------------- binary

class _BinaryReader:
    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as error:
            raise ModelError(f"{path}: cannot read ({error.strerror or error})") from error
        self.offset = 0

    def read(self, fmt: str, what: str):
        size = struct.calcsize(fmt)
        if self.offset + size > len(self.data):
            raise ModelError(f"{self.path}: truncated at byte {self.offset} while reading {what} "
                             f"(file is {len(self.data)} bytes)")
        values = struct.unpack_from(fmt, self.data, self.offset)
        self.offset += size
        return values

    def skip(self, size: int, what: str):
        if self.offset + size > len(self.data):
            raise ModelError(f"{self.path}: truncated at byte {self.offset} while reading {what} "
                             f"(needs {size} bytes, file is {len(self.data)} bytes)")
        self.offset += size

    def string(self, what: str) -> str:
        end = self.data.find(b"\0", self.offset)
        if end < 0:
            raise ModelError(f"{self.path}: truncated at byte {self.offset} while reading {what}")
        raw = self.data[self.offset:end]
        self.offset = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as error:
            raise ModelError(f"{self.path}: {what} is not valid UTF-8") from error

    def count(self, what: str, min_item_size: int) -> int:
        (n,) = self.read("<Q", f"the number of {what}")
        if n * min_item_size > len(self.data) - self.offset:
            raise ModelError(f"{self.path}: says it holds {n} {what}, but the file is only "
                             f"{len(self.data)} bytes (truncated or not a COLMAP file)")
        return n

    def finish(self):
        extra = len(self.data) - self.offset
        if extra:
            raise ModelError(f"{self.path}: {extra} unexpected bytes after the last record "
                             f"(byte {self.offset}): not a COLMAP file of this kind?")


def _read_cameras_bin(path: Path) -> dict:
    r = _BinaryReader(path)
    cameras = {}
    for i in range(r.count("cameras", 24)):
        where = f"byte {r.offset}"
        camera_id, model_id, width, height = r.read("<IiQQ", f"camera {i + 1}")
        if model_id not in CAMERA_MODELS:
            _check_camera(path, where, camera_id, model_id, width, height, [])
        count = CAMERA_MODELS[model_id][1]
        params = r.read(f"<{count}d", f"the parameters of camera {camera_id}")
        cameras[camera_id] = _check_camera(path, where, camera_id, model_id, width, height, params)
    r.finish()
    return cameras


def _read_images_bin(path: Path) -> dict:
    r = _BinaryReader(path)
    images = {}
    for i in range(r.count("images", 64 + 1 + 8)):
        values = r.read("<I7dI", f"image {i + 1}")
        image_id, camera_id = values[0], values[8]
        name = r.string(f"the name of image {image_id}")
        (num_points2D,) = r.read("<Q", f"the point count of image {image_id} ({name})")
        r.skip(24 * num_points2D, f"the {num_points2D} points of image {image_id} ({name})")
        _add_image(images, path, f"byte {r.offset}", image_id, values[1:5], values[5:8],
                   camera_id, name, num_points2D)
    r.finish()
    return images


def _add_image(images, path, where, image_id, qvec, tvec, camera_id, name, num_points2D):
    if image_id in images:
        raise ModelError(f"{path}: {where}: image id {image_id} appears twice")
    qvec, tvec = np.asarray(qvec, np.float64), np.asarray(tvec, np.float64)
    if not (np.all(np.isfinite(qvec)) and np.all(np.isfinite(tvec))) or np.linalg.norm(qvec) < 1e-12:
        raise ModelError(f"{path}: {where}: image {image_id} ({name}) has an invalid pose")
    if not name:
        raise ModelError(f"{path}: {where}: image {image_id} has an empty name")
    images[image_id] = Image(int(image_id), qvec, tvec, int(camera_id), name, int(num_points2D))


_POINT_HEADER = 51  # id u64, xyz 3 f64, rgb 3 u8, error f64, track length u64


def _read_points3D_bin(path: Path, progress=None) -> Points:
    r = _BinaryReader(path)
    data = r.data
    n = r.count("points", _POINT_HEADER)
    # Each record is a 51-byte header then 8 bytes per track element. Only the
    # record starts need a sequential walk; the fields are then gathered with numpy.
    starts = [0] * n
    offset = 8
    read_length = struct.Struct("<Q").unpack_from
    size = len(data)
    chunk = 1 << 17
    try:
        for i in range(n):
            starts[i] = offset
            offset += _POINT_HEADER + 8 * read_length(data, offset + 43)[0]
            if not i % chunk and progress is not None:
                progress.update(0.8 * i / n, "reading points")
    except struct.error:
        offset = size + 1
    if offset > size:
        starts_arr = np.array(starts, np.int64)
        bad = _first_truncated(data, starts_arr)
        raise ModelError(f"{path}: truncated at byte {starts[bad]}: point {bad + 1} of {n} does not fit "
                         f"(file is {size} bytes)")
    if offset != size:
        r.offset = offset
        r.finish()
    starts = np.array(starts, np.int64)
    field_at = _Gatherer(data, starts)
    points = Points(
        ids=field_at(0, "<u8"),
        xyz=np.stack([field_at(8 + 8 * k, "<f8") for k in range(3)], axis=1),
        rgb=np.frombuffer(data, np.uint8)[starts[:, None] + np.arange(32, 35)],
        error=field_at(35, "<f8"),
        track_length=field_at(43, "<u8").astype(np.int64),
    )
    if progress is not None:
        progress.update(1.0, "points read")
    _check_points(path, points)
    return points


def _first_truncated(data, starts):
    ends = starts + _POINT_HEADER
    valid = ends <= len(data)
    lengths = np.zeros(len(starts), np.int64)
    lengths[valid] = _gather(data, starts[valid] + 43, "<u8").astype(np.int64)
    ends = ends + 8 * lengths
    over = np.nonzero(~valid | (ends > len(data)) | (starts == 0))[0]
    return int(over[0]) if len(over) else len(starts) - 1


def _gather(data: bytes, positions: np.ndarray, dtype: str) -> np.ndarray:
    """Values of an 8-byte ``dtype`` at arbitrary byte ``positions`` of ``data``."""
    return _Gatherer(data, positions)(0, dtype)


class _Gatherer:
    """Reads 8-byte fields at ``starts + delta`` of ``data``, for arbitrary byte starts.

    One view of the buffer per byte alignment (0..7) turns every lookup into a
    plain integer index; the starts are grouped by alignment once, for all fields.
    """

    def __init__(self, data: bytes, starts: np.ndarray):
        self.data, self.starts = data, starts
        residue = starts & 7
        self.groups = [(k, np.nonzero(residue == k)[0]) for k in range(8)]
        self.groups = [(k, idx) for k, idx in self.groups if len(idx)]

    def __call__(self, delta: int, dtype: str) -> np.ndarray:
        out = np.empty(len(self.starts), np.dtype(dtype))
        for k, idx in self.groups:
            align = (k + delta) & 7
            view = np.frombuffer(self.data, dtype, count=(len(self.data) - align) // 8, offset=align)
            out[idx] = view[(self.starts[idx] + (delta - align)) >> 3]
        return out


def _check_points(path, points: Points) -> None:
    if len(points) and not np.all(np.isfinite(points.xyz)):
        bad = int(np.nonzero(~np.all(np.isfinite(points.xyz), axis=1))[0][0])
        raise ModelError(f"{path}: point {points.ids[bad]} has non-finite coordinates")
    if len(np.unique(points.ids)) != len(points):
        raise ModelError(f"{path}: some point ids appear twice")


def _read_rigs_bin(path: Path) -> dict:
    r = _BinaryReader(path)
    rigs = {}
    for i in range(r.count("rigs", 8)):
        rig_id, num_sensors = r.read("<II", f"rig {i + 1}")
        rig = Rig(rig_id, None)
        if num_sensors > 0:
            sensor_type, sensor_id = r.read("<iI", f"the reference sensor of rig {rig_id}")
            rig.ref_sensor = (_sensor_type(path, sensor_type), sensor_id)
        for _ in range(max(0, num_sensors - 1)):
            sensor_type, sensor_id, has_pose = r.read("<iIB", f"a sensor of rig {rig_id}")
            pose = None
            if has_pose:
                values = r.read("<7d", f"the pose of sensor {sensor_id} of rig {rig_id}")
                pose = (np.array(values[:4]), np.array(values[4:]))
            rig.sensors[(_sensor_type(path, sensor_type), sensor_id)] = pose
        rigs[rig_id] = rig
    r.finish()
    return rigs


def _read_frames_bin(path: Path) -> dict:
    r = _BinaryReader(path)
    frames = {}
    for i in range(r.count("frames", 68)):
        values = r.read("<II7dI", f"frame {i + 1}")
        frame = Frame(values[0], values[1], np.array(values[2:6]), np.array(values[6:9]))
        for _ in range(values[9]):
            sensor_type, sensor_id, data_id = r.read("<iIQ", f"the data ids of frame {frame.frame_id}")
            frame.data_ids.append((_sensor_type(path, sensor_type), sensor_id, data_id))
        frames[frame.frame_id] = frame
    r.finish()
    return frames


def _sensor_type(path, value) -> str:
    if isinstance(value, str):
        if value not in SENSOR_TYPE_IDS:
            raise ModelError(f"{path}: unknown sensor type {value!r}")
        return value
    if value not in SENSOR_TYPES:
        raise ModelError(f"{path}: unknown sensor type {value}")
    return SENSOR_TYPES[value]


# ----------------------------------------------------------------------------- text

def _read_text_lines(path: Path) -> list:
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as error:
        raise ModelError(f"{path}: not a text file (byte {error.start} is not UTF-8)") from error
    except OSError as error:
        raise ModelError(f"{path}: cannot read ({error.strerror or error})") from error


def _text_lines(path: Path):
    """(line number, text) of the data lines (comments and blank lines skipped)."""
    for number, line in enumerate(_read_text_lines(path), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            yield number, stripped


class _Line:
    """Token access for one text line, with errors that name file, line and field."""

    def __init__(self, path, number, tokens):
        self.path, self.number, self.tokens = path, number, tokens

    def error(self, message):
        return ModelError(f"{self.path}: line {self.number}: {message}")

    def need(self, count, layout):
        if len(self.tokens) < count:
            raise self.error(f"expected {layout}, found {len(self.tokens)} value(s)")

    def int(self, index, what):
        try:
            return int(self.tokens[index])
        except (ValueError, IndexError):
            raise self.error(f"{what} is not an integer: {self.tokens[index:index + 1]}") from None

    def floats(self, start, count, what):
        try:
            values = np.array([float(v) for v in self.tokens[start:start + count]])
        except ValueError:
            raise self.error(f"{what} are not numbers: {' '.join(self.tokens[start:start + count])}") from None
        if len(values) != count:
            raise self.error(f"{what}: expected {count} values, found {len(values)}")
        return values


def _read_cameras_txt(path: Path) -> dict:
    cameras = {}
    for number, text in _text_lines(path):
        line = _Line(path, number, text.split())
        line.need(5, "CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
        camera_id = line.int(0, "CAMERA_ID")
        model = line.tokens[1]
        if model not in MODEL_IDS:
            raise line.error(f"camera {camera_id} has an unknown camera model {model!r} "
                             f"(known: {', '.join(MODEL_IDS)})")
        params = line.floats(4, len(line.tokens) - 4, "the camera parameters")
        if camera_id in cameras:
            raise line.error(f"camera id {camera_id} appears twice")
        cameras[camera_id] = _check_camera(path, f"line {number}", camera_id, MODEL_IDS[model],
                                           line.int(2, "WIDTH"), line.int(3, "HEIGHT"), params)
    return cameras


def _read_images_txt(path: Path) -> dict:
    images = {}
    # images.txt has two lines per image; blank POINTS2D lines count, so walk raw lines.
    raw = _read_text_lines(path)
    i = 0
    while i < len(raw):
        stripped = raw[i].strip()
        if not stripped or stripped.startswith("#"):
            i += 1
            continue
        tokens = stripped.split()
        line = _Line(path, i + 1, tokens)
        if len(tokens) < 10:
            raise line.error(f"expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                             f"found {len(tokens)} value(s)")
        image_id = line.int(0, "IMAGE_ID")
        pose = line.floats(1, 7, "the pose (QW QX QY QZ TX TY TZ)")
        camera_id = line.int(8, "CAMERA_ID")
        # COLMAP splits on single spaces: a name is the rest of the line only if
        # it has no spaces, so take the 10th field onward as one name.
        name = stripped.split(None, 9)[9]
        points_line = raw[i + 1].strip() if i + 1 < len(raw) else None
        if points_line is None:
            raise line.error(f"image {image_id} ({name}) has no POINTS2D line after it (truncated file?)")
        count = len(points_line.split())
        if count % 3:
            raise ModelError(f"{path}: line {i + 2}: POINTS2D of image {image_id} has {count} values, "
                             "not a multiple of 3 (X Y POINT3D_ID)")
        _add_image(images, path, f"line {i + 1}", image_id, pose[:4], pose[4:], camera_id, name, count // 3)
        i += 2
    return images


def _read_points3D_txt(path: Path, progress=None) -> Points:
    lines = list(_text_lines(path))
    n = len(lines)
    ids = np.empty(n, np.uint64)
    values = np.empty((n, 7), np.float64)
    track_length = np.empty(n, np.int64)
    for k, (number, text) in enumerate(lines):
        tokens = text.split()
        if len(tokens) < 8 or (len(tokens) - 8) % 2:
            raise ModelError(f"{path}: line {number}: expected POINT3D_ID X Y Z R G B ERROR "
                             f"TRACK[] (pairs), found {len(tokens)} value(s)")
        try:
            ids[k] = int(tokens[0])
            values[k] = [float(v) for v in tokens[1:8]]
        except ValueError:
            raise ModelError(f"{path}: line {number}: not numbers: {' '.join(tokens[:8])}") from None
        track_length[k] = (len(tokens) - 8) // 2
        if progress is not None and not k % 65536:
            progress.update(k / max(n, 1), "reading points")
    rgb = values[:, 3:6]
    if n and (rgb.min() < 0 or rgb.max() > 255):
        bad = int(np.nonzero((rgb < 0).any(1) | (rgb > 255).any(1))[0][0])
        raise ModelError(f"{path}: line {lines[bad][0]}: colour outside 0..255")
    points = Points(ids, values[:, :3].copy(), rgb.astype(np.uint8), values[:, 6].copy(), track_length)
    _check_points(path, points)
    return points


def _read_rigs_txt(path: Path) -> dict:
    rigs = {}
    for number, text in _text_lines(path):
        line = _Line(path, number, text.split())
        line.need(2, "RIG_ID NUM_SENSORS ...")
        rig = Rig(line.int(0, "RIG_ID"), None)
        num_sensors = line.int(1, "NUM_SENSORS")
        pos = 2
        if num_sensors > 0:
            line.need(4, "RIG_ID NUM_SENSORS REF_SENSOR_TYPE REF_SENSOR_ID")
            rig.ref_sensor = (_sensor_type(path, line.tokens[2]), line.int(3, "REF_SENSOR_ID"))
            pos = 4
        for _ in range(max(0, num_sensors - 1)):
            line.need(pos + 3, "SENSOR_TYPE SENSOR_ID HAS_POSE for every sensor")
            sensor = (_sensor_type(path, line.tokens[pos]), line.int(pos + 1, "SENSOR_ID"))
            has_pose = line.tokens[pos + 2] == "1"
            pos += 3
            pose = None
            if has_pose:
                values = line.floats(pos, 7, "the sensor pose")
                pose = (values[:4], values[4:])
                pos += 7
            rig.sensors[sensor] = pose
        rigs[rig.rig_id] = rig
    return rigs


def _read_frames_txt(path: Path) -> dict:
    frames = {}
    for number, text in _text_lines(path):
        line = _Line(path, number, text.split())
        line.need(10, "FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS DATA_IDS[]")
        pose = line.floats(2, 7, "RIG_FROM_WORLD")
        frame = Frame(line.int(0, "FRAME_ID"), line.int(1, "RIG_ID"), pose[:4], pose[4:])
        count = line.int(9, "NUM_DATA_IDS")
        line.need(10 + 3 * count, f"{count} DATA_IDS (SENSOR_TYPE SENSOR_ID DATA_ID)")
        for k in range(count):
            pos = 10 + 3 * k
            frame.data_ids.append((_sensor_type(path, line.tokens[pos]), line.int(pos + 1, "SENSOR_ID"),
                                   line.int(pos + 2, "DATA_ID")))
        frames[frame.frame_id] = frame
    return frames


_BINARY = {"cameras": _read_cameras_bin, "images": _read_images_bin, "points3D": _read_points3D_bin,
           "rigs": _read_rigs_bin, "frames": _read_frames_bin}
_TEXT = {"cameras": _read_cameras_txt, "images": _read_images_txt, "points3D": _read_points3D_txt,
         "rigs": _read_rigs_txt, "frames": _read_frames_txt}
