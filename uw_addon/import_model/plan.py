"""Import of a COLMAP model or workspace: everything but the Blender data.

:func:`load` finds the model, reads and validates it fully, and turns it into an
:class:`ImportPlan` (camera intrinsics as Blender camera settings, camera
matrices, photo paths, points, meshes, warnings). :mod:`uw_addon.blender.import_scene` then
builds the scene from the plan. Parsing never touches Blender, so the operator
runs it in a worker thread and a bad file leaves nothing half-imported.

Conventions (the scene contract shared with trimming and recolouring):
world space is COLMAP's world (no axis flip); only cameras are converted, from
COLMAP's camera frame (+Z forward, +Y down) to Blender's (-Z forward, +Y up).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..options import option
from ..deps import pycolmap as _pycolmap
from ..geometry.camera import Camera, intrinsics
from ..io import colmap, ply
from ..io.colmap import ModelError
from ..io.images import header_size
from ..io.workspace import Location, WorkspaceError, locate, safe_photo_path

MESH_FILES = (("fused.ply", "points"), ("meshed-poisson.ply", "mesh"), ("meshed-delaunay.ply", "mesh"))
SENSOR_MM = 36.0
# COLMAP camera axes (x right, y down, z forward) seen from Blender's (x right, y up, -z forward).
COLMAP_TO_BLENDER_CAMERA = np.diag([1.0, -1.0, -1.0])


class ModelImportError(Exception):
    """A model that cannot be imported; the message names the file or folder."""


@dataclass
class ImportOptions:
    path: str                        # a model folder (cameras/images/points3D) or a workspace
    images_dir: str | None = option(None, "the photos' folder (unset: found beside the model)", flag="--images",
                                    metavar="DIR")
    import_photos: bool = option(True, "the photos as the cameras' background images", off="--no-photos",
                                 panel="main", label="Photos as Backgrounds")
    import_points: bool = option(True, "the sparse point cloud", off="--no-points", label="Points")
    import_meshes: bool = option(True, "the workspace's fused.ply, meshed-poisson.ply and meshed-delaunay.ply",
                                 off="--no-meshes", panel="main", label="Meshes")
    prefer_undistorted: bool = option(True, "in a workspace, the undistorted dense model when its photos are "
                                            "there (off: sparse/0)", off="--sparse")
    undistort_dir: str | None = option(None, "undistort a distorted model and its photos with pycolmap into "
                                             "this folder first, then import the exact pinhole result",
                                       flag="--undistort", metavar="DIR")
    animate: bool = option(False, "a camera that flies through the poses, one frame per photo", flag="--animate",
                           panel="main", label="Camera Path")
    point_radius: float | None = option(None, "point display radius (unset: from the scene size)", low=0.0,
                                        metavar="R")
    import_cameras: bool = option(True, "one camera per registered photo, its pose and lens as COLMAP solved "
                                        "them", off="--no-cameras", label="Cameras")
    image_planes: bool = option(False, "each photo on a plane in front of its camera, filling its view",
                                panel="main", label="Image Planes")
    image_plane_depth: float | None = option(None, "distance of the image planes in front of their cameras "
                                                   "(unset: a tenth of the scene size)", low=0.0, metavar="D")
    name: str | None = option(None, "collection name (unset: the model or workspace folder name)")


@dataclass
class Intrinsics:
    """Blender camera settings that reproduce a pinhole camera exactly."""
    lens: float
    sensor_width: float
    sensor_height: float
    sensor_fit: str  # "HORIZONTAL" or "VERTICAL"
    shift_x: float
    shift_y: float
    pixel_aspect_x: float  # scene settings: Blender's pixel aspect is per scene
    pixel_aspect_y: float


@dataclass
class CameraPlan:
    """One Blender camera: the image's pinhole camera and how Blender reproduces it."""
    name: str            # object name (the image name)
    image_id: int
    camera_id: int
    model: str           # COLMAP's camera model (its distortion is not reproduced)
    camera: Camera       # the pinhole part, in COLMAP's conventions
    intrinsics: Intrinsics
    matrix_world: np.ndarray  # 4x4 Blender camera object matrix
    photo: str | None = None  # absolute path of the photo, when present

    @property
    def width(self) -> int:
        return self.camera.width

    @property
    def height(self) -> int:
        return self.camera.height


@dataclass
class MeshPlan:
    name: str
    role: str  # "points" or "mesh"
    ply: ply.PlyMesh
    point_attributes: dict = field(default_factory=dict)


@dataclass
class ImportPlan:
    name: str
    source: str           # absolute path of the model folder or workspace
    model_dir: str
    images_dir: str | None
    cameras: list
    points: colmap.Points | None
    meshes: list
    extent: float         # size of the scene (for display sizes and clipping)
    warnings: list = field(default_factory=list)


# ----------------------------------------------------------------------------- geometry

def blender_intrinsics(fx, fy, cx, cy, width, height) -> Intrinsics:
    """Blender camera settings for a pinhole camera in COLMAP pixels.

    Blender's view plane is ``viewfac`` x-pixels across its fitted side (width for
    HORIZONTAL fit, ``ycor * height`` for VERTICAL, ``ycor = aspect_y / aspect_x``),
    shifts are in units of ``viewfac``, and fy/fx = aspect_x/aspect_y. COLMAP puts
    pixel centres at +0.5, so the image spans 0..width, whose centre is width / 2.
    """
    if fy >= fx:
        aspect_x, aspect_y = fy / fx, 1.0
    else:
        aspect_x, aspect_y = 1.0, fx / fy
    ycor = aspect_y / aspect_x
    # The fitted side spans the sensor: lens / sensor = focal / side, in that side's pixels.
    if width * aspect_x >= height * aspect_y:
        fit, viewfac, focal_per_side = "HORIZONTAL", width, fx / width
    else:
        fit, viewfac, focal_per_side = "VERTICAL", ycor * height, fy / height
    sensor = SENSOR_MM
    lens = focal_per_side * sensor
    if lens < 1.0:  # Blender's smallest lens: grow the sensor instead
        sensor, lens = sensor / lens, 1.0
    return Intrinsics(
        lens=lens, sensor_width=sensor, sensor_height=sensor, sensor_fit=fit,
        shift_x=(width / 2.0 - cx) / viewfac,
        shift_y=(cy - height / 2.0) * ycor / viewfac,
        pixel_aspect_x=aspect_x, pixel_aspect_y=aspect_y)


def camera_matrix_world(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Blender object matrix of a camera whose COLMAP pose is ``x_cam = R x_world + t``."""
    matrix = np.eye(4)
    matrix[:3, :3] = rotation.T @ COLMAP_TO_BLENDER_CAMERA
    matrix[:3, 3] = -rotation.T @ translation
    return matrix


def continuous_quaternions(quaternions) -> np.ndarray:
    """(N,4) quaternions with each one's sign flipped to side with the one before.

    q and -q are the same rotation, but Blender interpolates the components: keys that
    change sign make the camera spin the long way round between them.
    """
    q = np.asarray(quaternions, np.float64).reshape(-1, 4)
    flips = np.einsum("ij,ij->i", q[1:], q[:-1]) < 0
    # Every flip so far changes the sign once more.
    odd = np.concatenate([[0], np.cumsum(flips)]) % 2 == 1
    return np.where(odd[:, None], -q, q)


# ----------------------------------------------------------------------------- finding things

# ----------------------------------------------------------------------------- load

def load(options: ImportOptions, progress=None) -> ImportPlan:
    """Read and check everything; raises :class:`ModelImportError` naming the file."""
    def step(fraction, message):
        if progress is not None:
            progress.update(fraction, message)

    step(0.0, "finding the model")
    try:
        location = locate(options.path, options.images_dir, options.prefer_undistorted)
    except WorkspaceError as error:
        raise ModelImportError(str(error)) from None
    warnings = list(location.notes)
    try:
        model = colmap.read_model(location.model_dir, progress.sub(0.02, 0.6) if progress else None)
    except ModelError as error:
        raise ModelImportError(str(error)) from error
    warnings += model.warnings
    images_dir = location.images_dir
    if options.undistort_dir and _distorted(model):
        model, images_dir = _undistort(model, images_dir, Path(options.undistort_dir), warnings)
        step(0.6, "undistorted")
    name = options.name or location.root.name
    step(0.6, "checking the photos")
    cameras = _camera_plans(model, images_dir if options.import_photos else None, warnings)
    points = model.points if options.import_points and len(model.points) else None
    meshes = []
    if options.import_meshes:
        step(0.7, "reading meshes")
        meshes = _mesh_plans(location, name, warnings)
    extent = _extent(points, cameras, meshes)
    if options.import_photos and images_dir is None:
        warnings.append(f"{location.model_dir}: no images folder found beside the model: the cameras "
                        "have no background photo (give the photos' folder)")
    step(1.0, "model read")
    return ImportPlan(name=name, source=str(location.root), model_dir=str(model.path),
                      images_dir=str(images_dir) if images_dir else None, cameras=cameras,
                      points=points, meshes=meshes, extent=extent, warnings=warnings)


def _distorted(model) -> bool:
    return any(c.model not in colmap.PINHOLE_MODELS and np.any(c.distortion != 0)
               for c in model.cameras.values())


def _check_undistort_folder(output: Path, model_dir: Path, images_dir: Path) -> None:
    """COLMAP writes ``output/images`` (the photos, same names), ``sparse/`` and ``stereo/``:
    the folder must be new, empty, or an earlier undistortion, and must not hold or lie
    inside the model or the photos, which it would overwrite."""
    out, model_dir, photos = (Path(p).resolve() for p in (output, model_dir, images_dir))
    for other, what in ((photos, "the photos"), (model_dir, "the model")):
        if out == other or out in other.parents or other in out.parents:  # out/images among them
            raise ModelImportError(f"{output}: cannot undistort into this folder: it overlaps {what} "
                               f"({other}), which undistortion would overwrite; choose a new folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "stereo").is_dir():
        raise ModelImportError(f"{output}: cannot undistort into this folder: it is not empty and not an earlier "
                           "undistortion (no stereo/ folder); choose a new or empty folder")


def _undistort(model, images_dir, output: Path, warnings):
    """pycolmap's undistortion into ``output`` (a COLMAP dense folder), then that model."""
    if images_dir is None:
        raise ModelImportError(f"{model.path}: cannot undistort without the photos (no images folder found)")
    _check_undistort_folder(output, model.path, Path(images_dir))
    pycolmap = _pycolmap()
    output.mkdir(parents=True, exist_ok=True)
    pycolmap.undistort_images(str(output), str(model.path), str(images_dir))
    try:
        undistorted = colmap.read_model(output / "sparse")
    except ModelError as error:
        raise ModelImportError(f"undistortion into {output} gave no readable model: {error}") from error
    warnings.append(f"{model.path}: undistorted with pycolmap into {output}; imported the "
                    "undistorted pinhole cameras and photos")
    return undistorted, output / "images"


def _camera_plans(model, images_dir: Path | None, warnings) -> list:
    images_file = model.path / f"images.{model.format}"
    plans = []
    missing, mismatched = [], []
    for image in sorted(model.images.values(), key=lambda im: im.name):
        camera = model.cameras[image.camera_id]
        try:
            photo = safe_photo_path(images_dir or Path("/nonexistent"), image.name)
        except ValueError:
            raise ModelImportError(f"{images_file}: image {image.image_id} is named {image.name!r}, which "
                               "climbs out of the images folder; refusing to import it") from None
        if camera.model == "EQUIRECTANGULAR":
            raise ModelImportError(f"{model.path / f'cameras.{model.format}'}: camera {camera.camera_id} is "
                               "EQUIRECTANGULAR: a panorama, not a perspective camera Blender can match")
        fx, fy = camera.focal
        cx, cy = camera.principal_point
        if images_dir is None:
            photo = None
        elif not photo.is_file():
            missing.append(image.name)
            photo = None
        else:
            size = header_size(photo)
            if size is not None and tuple(size) != (camera.width, camera.height):
                mismatched.append((image.name, size, camera))
        pinhole = Camera(intrinsics(fx, fy, cx, cy), image.rotation, np.asarray(image.tvec, np.float64),
                         camera.width, camera.height, image.name)
        plans.append(CameraPlan(
            name=image.name, image_id=image.image_id, camera_id=camera.camera_id, model=camera.model,
            camera=pinhole, intrinsics=blender_intrinsics(fx, fy, cx, cy, camera.width, camera.height),
            matrix_world=camera_matrix_world(pinhole.R, pinhole.t), photo=str(photo) if photo else None))
    if missing:
        warnings.append(f"{images_dir}: {len(missing)} photo(s) named in {images_file.name} are not "
                        f"there (e.g. {missing[0]}): those cameras have no background photo")
    if mismatched:
        name, (w, h), camera = mismatched[0]
        warnings.append(f"{images_dir}: {len(mismatched)} photo(s) differ in size from their camera "
                        f"(e.g. {name} is {w}x{h}, camera {camera.camera_id} says "
                        f"{camera.width}x{camera.height}); imported the cameras' size: the photos "
                        "were probably resized before reconstruction")
    _distortion_warnings(model, warnings)
    _scene_setting_warnings(plans, warnings)
    return plans


def _distortion_warnings(model, warnings):
    """One warning per camera model that has distortion: the pinhole part is what is imported."""
    cameras_file = model.path / f"cameras.{model.format}"
    by_model = {}
    for camera in model.cameras.values():
        if camera.model not in colmap.PINHOLE_MODELS and np.any(camera.distortion != 0):
            by_model.setdefault(camera.model, []).append(camera)
    for name, cameras in sorted(by_model.items()):
        kind = "a fisheye model" if name in colmap.FISHEYE_MODELS else "lens distortion"
        largest = max(float(np.abs(c.distortion).max()) for c in cameras)
        ids = ", ".join(str(c.camera_id) for c in cameras[:5]) + (" ..." if len(cameras) > 5 else "")
        warnings.append(f"{cameras_file}: {len(cameras)} camera(s) ({ids}) are {name} ({kind}, largest "
                        f"parameter {largest:.4g}): imported the pinhole part only, so the photos "
                        "match the points exactly only near the principal point (undistort to match "
                        "everywhere)")


def _scene_setting_warnings(plans, warnings):
    sizes = {(p.width, p.height) for p in plans}
    ratios = {round(p.camera.fy / p.camera.fx, 9) for p in plans}
    if len(sizes) > 1 and plans:
        warnings.append(f"the cameras have {len(sizes)} different sizes; Blender's render resolution is "
                        f"per scene: it is set for {plans[0].name}; each camera keeps its size in "
                        "colmap_width/colmap_height")
    if len(ratios) > 1:
        warnings.append("the cameras have different fy/fx ratios; Blender's pixel aspect is per scene: "
                        f"it is set for {plans[0].name}")


def _mesh_plans(location: Location, name: str, warnings) -> list:
    plans, seen = [], set()
    for folder in location.mesh_dirs:
        for filename, role in MESH_FILES:
            path = folder / filename
            if not path.is_file() or filename in seen:
                continue
            seen.add(filename)
            try:
                mesh = ply.read_ply(path)
            except ply.PlyError as error:
                raise ModelImportError(str(error)) from error
            attributes = {}
            if "value" in mesh.attributes:  # Poisson's per-vertex density
                attributes["density"] = mesh.attributes["value"]
            if mesh.face_lists is not None:
                warnings.append(f"{path}: faces of mixed sizes were triangulated as fans")
                mesh.faces = _fan_triangulate(mesh.face_lists)
            label = f"{name} fused" if role == "points" else f"{name} {Path(filename).stem}"
            if role == "mesh" and mesh.faces is None:
                warnings.append(f"{path}: has no faces; imported as points")
            plans.append(MeshPlan(label, role, mesh, attributes))
    return plans


def _fan_triangulate(face_lists) -> np.ndarray:
    triangles = [np.stack([np.full(len(f) - 2, f[0]), f[1:-1], f[2:]], axis=1)
                 for f in face_lists if len(f) >= 3]
    return np.concatenate(triangles).astype(np.int32) if triangles else None


def _extent(points, cameras, meshes) -> float:
    chunks = [p.matrix_world[:3, 3][None] for p in cameras]
    if points is not None:
        chunks.append(points.xyz)
    chunks += [m.ply.vertices for m in meshes]
    if not chunks:
        return 1.0
    xyz = np.concatenate(chunks)
    xyz = xyz[::max(1, len(xyz) // 200_000)]  # a sample is enough for a size
    low, high = np.percentile(xyz, [2, 98], axis=0) if len(xyz) > 50 else (xyz.min(0), xyz.max(0))
    return float(max(np.linalg.norm(high - low), 1e-6))
