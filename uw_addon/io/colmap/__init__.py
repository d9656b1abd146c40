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
of native code loses the user's session (docs/decisions/colmap-reader.md).
"""

from __future__ import annotations

from pathlib import Path

from . import binary, text
from .model import (CAMERA_MODELS, FISHEYE_MODELS, INVALID_POINT3D_ID, MODEL_FILES, MODEL_IDS, PINHOLE_MODELS,
                    RIG_FILES, Camera, Frame, Image, Model, ModelError, Points, Rig, _check, matrix_to_quaternion,
                    quaternion_to_matrix)

__all__ = ["CAMERA_MODELS", "FISHEYE_MODELS", "INVALID_POINT3D_ID", "MODEL_FILES", "MODEL_IDS", "PINHOLE_MODELS",
           "RIG_FILES", "Camera", "Frame", "Image", "Model", "ModelError", "Points", "Rig", "looks_like_model",
           "matrix_to_quaternion", "model_format", "quaternion_to_matrix", "read_model"]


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
    readers = binary.READERS if ext == "bin" else text.READERS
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
