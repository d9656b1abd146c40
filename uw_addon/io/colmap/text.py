"""COLMAP's text model files (``*.txt``), line by line, every error naming the file and line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from .model import Frame, MODEL_IDS, ModelError, Points, Rig, _add_image, _check_camera, _check_points, _sensor_type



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


READERS = {"cameras": _read_cameras_txt, "images": _read_images_txt, "points3D": _read_points3D_txt,
           "rigs": _read_rigs_txt, "frames": _read_frames_txt}
