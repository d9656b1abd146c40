"""COLMAP's binary model files (``*.bin``), read with numpy: fixed-size records in one
``np.frombuffer``, variable tracks skipped by their length."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
from .model import CAMERA_MODELS, Frame, ModelError, Points, Rig, _add_image, _check_camera, _check_points, _sensor_type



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


READERS = {"cameras": _read_cameras_bin, "images": _read_images_bin, "points3D": _read_points3D_bin,
           "rigs": _read_rigs_bin, "frames": _read_frames_bin}
