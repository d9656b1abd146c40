"""The scene side of cocoon trimming: find the data, preview the cocoon, delete it.

``bpy`` is imported inside the functions. The steps are split so that the UI
can read arrays on the main thread (:func:`gather`), classify in a worker
(:func:`classify`), and change the mesh on the main thread again
(:func:`write_preview`, :func:`delete_faces`). The CLI and the tests call the
same functions in a row.

Scene contract (the importer's): one reconstruction per collection with a
``uw_source`` property; cameras have ``uw_role == "camera"``, the cloud
``uw_role == "points"`` (a fused cloud's name ends in "fused"), meshes
``uw_role == "mesh"`` with a float point attribute "density"; world space is
COLMAP's.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from .. import trim
from ..geometry.camera import Camera, intrinsics
from ..geometry.mesh import face_geometry
from .mesh import corner_arrays, mesh_triangles, mesh_vertices, object_matrix

PREVIEW_ATTRIBUTE = "uw_cocoon"         # face BOOLEAN: marked as cocoon by the preview
SCORE_ATTRIBUTE = "uw_cocoon_score"     # face FLOAT: distance to the points in spacings
PREVIEW_GEOMETRY = "uw_cocoon_geometry"  # mesh property: fingerprint of the geometry the preview saw
PREVIEW_REFERENCE = "uw_cocoon_reference"  # mesh property: the scale the preview measured (geometric mode)
TRIM_REFERENCE = "uw_trim_reference"       # object property: that scale, for the geometry and placement the trim left


class TrimSceneError(Exception):
    """A problem the user can fix (wrong object, nothing to trim ...)."""


@dataclass
class TrimInput:
    """Everything the classification needs, read from the scene as arrays."""

    object_name: str
    vertices: np.ndarray        # world coordinates
    triangles: np.ndarray
    triangle_polygon: np.ndarray  # polygon index of each triangle
    polygon_count: int
    points: np.ndarray | None
    points_name: str | None
    cameras: list | None  # geometry.camera.Camera
    density: np.ndarray | None
    notes: list = field(default_factory=list)
    reference: dict = field(default_factory=dict)  # the scale of the trim that made this mesh


@dataclass
class PolygonResult:
    """The classification per Blender polygon."""

    cocoon: np.ndarray          # (P,) bool
    score: np.ndarray           # (P,) float
    area: np.ndarray            # (P,) world area
    trim_result: trim.TrimResult
    notes: list

    def summary(self) -> dict:
        total = float(self.area.sum())
        removed = float(self.area[self.cocoon].sum())
        summary = self.trim_result.summary()
        summary.update(faces_before=int(len(self.cocoon)), faces_removed=int(self.cocoon.sum()),
                       area_removed_fraction=round(removed / total, 6) if total > 0 else 0.0,
                       warnings=self.notes + summary["warnings"])
        return summary


def _world(points, matrix):
    points = np.asarray(points, np.float64)
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def is_point_cloud(obj) -> bool:
    return obj is not None and obj.type == "MESH" and len(obj.data.polygons) == 0 and len(obj.data.vertices) > 0


def reconstruction_objects(obj):
    """The objects of the reconstruction ``obj`` belongs to (its collection's, innermost
    first a collection with ``uw_source``), or of its own collections otherwise."""
    import bpy  # lazy: the core imports without Blender
    holders = [c for c in bpy.data.collections if obj.name in c.all_objects and "uw_source" in c]
    if holders:
        return list(min(holders, key=lambda c: len(c.all_objects)).all_objects)
    objects = []
    for collection in obj.users_collection:
        objects.extend(collection.all_objects)
    return objects


def find_points(obj):
    """The reconstruction's point cloud object for ``obj`` (a fused cloud preferred), or None."""
    clouds = [o for o in reconstruction_objects(obj)
              if o.get("uw_role") == "points" and is_point_cloud(o) and o is not obj]
    if not clouds:
        return None
    fused = [o for o in clouds if o.name.lower().endswith("fused")]
    return max(fused or clouds, key=lambda o: len(o.data.vertices))


def find_cameras(obj):
    """The reconstruction's camera objects (cameras_from_objects keeps the perspective ones)."""
    return [o for o in reconstruction_objects(obj) if o.get("uw_role") == "camera"]


def cameras_from_objects(camera_objects, default_size=None) -> list | None:
    """COLMAP-convention pinhole cameras from Blender camera objects.

    Blender looks down its local -Z with +Y up; COLMAP down +Z with +Y down. The
    image size is the ``colmap_width``/``colmap_height`` properties, else
    ``default_size`` (the scene's render size, for cameras the user picked; without
    either the camera is left out); focal lengths and principal point are the
    importer's ``colmap_pinhole`` [fx, fy, cx, cy] when present, else follow
    Blender's lens, sensor fit and shift.
    """
    rows = []
    for cam in camera_objects:
        if cam.type != "CAMERA" or cam.data.type != "PERSP":
            continue
        width, height = cam.get("colmap_width"), cam.get("colmap_height")
        if not width or not height:
            width, height = default_size or (None, None)
        if not width or not height:
            continue
        width, height = float(width), float(height)
        matrix = object_matrix(cam)
        rotation = matrix[:3, :3] / np.linalg.norm(matrix[:3, :3], axis=0)  # drop scale
        R = np.diag([1.0, -1.0, -1.0]) @ rotation.T
        if "colmap_pinhole" in cam:  # the importer keeps COLMAP's exact numbers
            fx, fy, cx, cy = (float(v) for v in cam["colmap_pinhole"])
            rows.append(Camera(intrinsics(fx, fy, cx, cy), R, -R @ matrix[:3, 3], int(width), int(height), cam.name))
            continue
        data = cam.data
        fit = data.sensor_fit
        if fit == "AUTO":
            fit = "HORIZONTAL" if width >= height else "VERTICAL"
            size_px, sensor = max(width, height), data.sensor_width
        elif fit == "HORIZONTAL":
            size_px, sensor = width, data.sensor_width
        else:
            size_px, sensor = height, data.sensor_height
        focal = data.lens / sensor * size_px
        cx = width / 2 - data.shift_x * size_px
        cy = height / 2 + data.shift_y * size_px
        rows.append(Camera(intrinsics(focal, focal, cx, cy), R, -R @ matrix[:3, 3], int(width), int(height),
                           cam.name))
    return rows or None


def _read_density(mesh):
    # "density" by the contract; "value" is the name in COLMAP's Poisson PLY.
    for name in ("density", "value"):
        attribute = mesh.attributes.get(name)
        if attribute is not None and attribute.domain == "POINT" and attribute.data_type == "FLOAT":
            break
    else:
        return None
    values = np.empty(len(mesh.vertices), np.float32)
    attribute.data.foreach_get("value", values)
    return values


def check_target(obj, selected=()):
    """The mesh to trim and the point cloud picked by selection (or None); raises
    :class:`TrimSceneError` with a plain sentence for anything else."""
    if obj is None:
        raise TrimSceneError("no active object: select the mesh to trim")
    if obj.type != "MESH":
        raise TrimSceneError(f"'{obj.name}' is a {obj.type.lower()}, not a mesh")
    picked = None
    others = [o for o in selected if o is not obj]
    meshes = [o.name for o in others if o.type == "MESH" and not is_point_cloud(o)]
    if meshes:
        raise TrimSceneError(f"several meshes are selected ({', '.join([obj.name] + meshes)}): "
                             "select only the mesh to trim (and, if you like, its point cloud)")
    clouds = [o for o in others if is_point_cloud(o)]
    if len(clouds) > 1:
        raise TrimSceneError("several point clouds are selected: pick one")
    if clouds:
        picked = clouds[0]
    return obj, picked


def render_size(scene) -> tuple[int, int]:
    render = scene.render
    scale = render.resolution_percentage / 100.0
    return int(render.resolution_x * scale), int(render.resolution_y * scale)


def gather(obj, points_obj=None, use_cameras=True, camera_objects=None) -> TrimInput:
    """Read the mesh (world space), its point cloud and cameras into arrays.

    ``camera_objects``: the user's pick (cameras without the importer's image size
    take the scene's render size); None: the reconstruction's own cameras."""
    if obj is None or obj.type != "MESH":
        raise TrimSceneError("the object to trim must be a mesh")
    with object_mode(obj):
        mesh = obj.data
        triangles, triangle_polygon = mesh_triangles(mesh)
        vertices = _world(mesh_vertices(mesh), object_matrix(obj))
        density, polygon_count = _read_density(mesh), len(mesh.polygons)
    notes = []
    if points_obj is None:
        points_obj = find_points(obj)
    elif not is_point_cloud(points_obj):
        raise TrimSceneError(f"'{points_obj.name}' is not a point cloud (a mesh with vertices only)")
    points = None
    if points_obj is not None:
        points = _world(mesh_vertices(points_obj.data), object_matrix(points_obj))
    else:
        notes.append("no point cloud found beside the mesh (pick one, or import the "
                     "reconstruction): only geometric criteria were used")
    reference = {}
    if points is None:  # only geometric mode measures against a kept scale
        with object_mode(obj):
            reference = stored_reference(obj)
    cameras = None
    if use_cameras and points is not None:
        if camera_objects is None:
            cameras = cameras_from_objects(find_cameras(obj))
        else:
            import bpy  # lazy: the core imports without Blender
            cameras = cameras_from_objects(camera_objects, render_size(bpy.context.scene))
            if cameras is None:
                notes.append("none of the picked objects is a perspective camera: camera support not used")
    return TrimInput(obj.name, vertices, triangles, triangle_polygon, polygon_count,
                     points, points_obj.name if points_obj else None, cameras, density, notes, reference)


def polygon_vote(triangle_polygon, polygon_count, triangle_mask, triangle_area):
    """A polygon is marked when most of its area (over its triangles) is marked;
    a zero-area polygon when any of its triangles is. Returns (mask, polygon areas)."""
    area = np.bincount(triangle_polygon, weights=triangle_area, minlength=polygon_count)
    marked = np.bincount(triangle_polygon, weights=triangle_area * triangle_mask, minlength=polygon_count)
    any_marked = np.bincount(triangle_polygon, weights=triangle_mask, minlength=polygon_count) > 0
    return np.where(area > 0, marked > 0.5 * area, any_marked), area


def classify(data: TrimInput, options: trim.TrimOptions | None = None, progress=None) -> PolygonResult:
    """Pure numpy (safe in a worker thread): the cocoon per polygon."""
    result = trim.classify(data.vertices, data.triangles, data.points, data.cameras,
                           data.density, options, None if progress is None else progress.sub(0.0, 0.95),
                           data.reference)
    cocoon, area = polygon_vote(data.triangle_polygon, data.polygon_count, result.cocoon, result.area)
    if progress is not None:  # the mesh's own faces, as the summary and the CLI count them
        progress.update(1.0, f"{int(cocoon.sum())} of {data.polygon_count} faces are cocoon")
    weight = np.bincount(data.triangle_polygon, weights=result.area, minlength=data.polygon_count)
    score = np.bincount(data.triangle_polygon, weights=result.area * result.score,
                        minlength=data.polygon_count) / np.maximum(weight, 1e-300)
    return PolygonResult(cocoon, score, area, result, list(data.notes))


def _set_face_attribute(mesh, name, data_type, values):
    attribute = mesh.attributes.get(name)
    if attribute is not None and (attribute.domain != "FACE" or attribute.data_type != data_type):
        mesh.attributes.remove(attribute)
        attribute = None
    if attribute is None:
        attribute = mesh.attributes.new(name, data_type, "FACE")
    attribute.data.foreach_set("value", values)


@contextlib.contextmanager
def object_mode(obj):
    """Object mode for the duration (Edit mode keeps the mesh in a BMesh, where the
    attribute arrays read as empty); Edit mode comes back afterwards."""
    import bpy  # lazy: the core imports without Blender
    editing = obj.mode == "EDIT"
    if editing:
        with bpy.context.temp_override(active_object=obj, object=obj):
            bpy.ops.object.mode_set(mode="OBJECT")
    try:
        yield
    finally:
        if editing:
            with bpy.context.temp_override(active_object=obj, object=obj):
                bpy.ops.object.mode_set(mode="EDIT")


def write_preview(obj, result: PolygonResult) -> None:
    """Mark the cocoon: a face selection plus the ``uw_cocoon`` face attribute."""
    with object_mode(obj):
        mesh = obj.data
        _check_unchanged(obj, len(result.cocoon))
        _set_face_attribute(mesh, PREVIEW_ATTRIBUTE, "BOOLEAN", result.cocoon)
        _set_face_attribute(mesh, SCORE_ATTRIBUTE, "FLOAT", result.score.astype(np.float32))
        mesh[PREVIEW_GEOMETRY] = geometry_fingerprint(mesh)
        mesh[PREVIEW_REFERENCE] = json.dumps(result.trim_result.reference)
        select_faces(mesh, result.cocoon)


def apply_result(obj, result: PolygonResult) -> int:
    """Delete a classification's cocoon at once (no preview labels written to be cleared
    again); the faces are selected first, as after a preview."""
    with object_mode(obj):
        _check_unchanged(obj, len(result.cocoon))
        select_faces(obj.data, result.cocoon)
    return delete_faces(obj, result.cocoon, result.trim_result.reference)



def geometry_fingerprint(mesh) -> str:
    """A digest of the vertex positions and the faces' corners (Object mode): a preview's
    labels hold only for the geometry they were computed on."""
    corners, _ = corner_arrays(mesh)
    loop_total = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("loop_total", loop_total)
    digest = hashlib.blake2b(digest_size=16)
    for array in (mesh_vertices(mesh), corners, loop_total):
        digest.update(memoryview(array))
    return digest.hexdigest()


def clear_preview(mesh) -> None:
    """Forget the preview's labels (after a deletion they describe another mesh)."""
    for name in (PREVIEW_ATTRIBUTE, SCORE_ATTRIBUTE):
        attribute = mesh.attributes.get(name)
        if attribute is not None:
            mesh.attributes.remove(attribute)
    for name in (PREVIEW_GEOMETRY, PREVIEW_REFERENCE):
        if name in mesh:
            del mesh[name]


def preview_reference(obj) -> dict:
    """The scale the last preview measured (geometric mode), for the deletion that applies it."""
    return json.loads(obj.data.get(PREVIEW_REFERENCE) or "{}")


def _keep_reference(obj, reference) -> None:
    """After a deletion: the trim's scale (world units), tied to the geometry and the
    placement it is valid for; any other deletion (largest piece, long faces) drops it."""
    if reference:
        if obj.mode == "EDIT":
            obj.update_from_editmode()  # the mesh data as it now is, for the fingerprint
        obj[TRIM_REFERENCE] = json.dumps(dict(reference, geometry=geometry_fingerprint(obj.data),
                                              matrix=np.ravel(object_matrix(obj)).tolist()))
    elif TRIM_REFERENCE in obj:
        del obj[TRIM_REFERENCE]


def stored_reference(obj) -> dict:
    """The scale of the trim that left this mesh, if it is still exactly that mesh where it
    was (any edit, a rescale or a move measures afresh). Object mode."""
    try:
        reference = json.loads(obj.get(TRIM_REFERENCE) or "{}")
    except (TypeError, ValueError):
        return {}
    geometry, matrix = reference.pop("geometry", None), reference.pop("matrix", None)
    if (not reference or geometry != geometry_fingerprint(obj.data) or matrix is None
            or not np.allclose(matrix, np.ravel(object_matrix(obj)), rtol=0, atol=1e-9)):
        return {}
    return reference


def _check_unchanged(obj, face_count, current=None):
    if (len(obj.data.polygons) if current is None else current) != face_count:
        raise TrimSceneError(f"'{obj.name}' changed since it was classified: run the preview again")


def select_faces(mesh, mask) -> None:
    """Select exactly the faces in ``mask`` (and their edges and vertices)."""
    mask = np.asarray(mask, bool)
    loop_start = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("loop_start", loop_start)
    loop_total = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("loop_total", loop_total)
    loop_selected = np.repeat(mask, loop_total)
    corner_vertex, corner_edge = corner_arrays(mesh)
    vertex_selected = np.zeros(len(mesh.vertices), bool)
    vertex_selected[corner_vertex[loop_selected]] = True
    edge_selected = np.zeros(len(mesh.edges), bool)
    edge_selected[corner_edge[loop_selected]] = True
    # Through the selection attributes: in bpy 5.0.1, after edges are computed
    # (mesh.update, from_pydata) ".select_edge" holds bools but is typed INT32_2D,
    # and ``edges.foreach_set("select")`` then segfaults. Recreate it as BOOLEAN.
    for name, domain, values in ((".select_vert", "POINT", vertex_selected),
                                 (".select_edge", "EDGE", edge_selected),
                                 (".select_poly", "FACE", mask)):
        attribute = mesh.attributes.get(name)
        if attribute is not None and attribute.data_type != "BOOLEAN":
            mesh.attributes.remove(attribute)
            attribute = None
        if attribute is None:
            attribute = mesh.attributes.new(name, "BOOLEAN", domain)
        attribute.data.foreach_set("value", values)
    mesh.update()


def preview_mask(obj):
    """The faces the last preview marked, or None if there was no preview or the
    mesh was edited since (its labels would be stale)."""
    with object_mode(obj):
        attribute = obj.data.attributes.get(PREVIEW_ATTRIBUTE)
        if attribute is None or attribute.domain != "FACE":
            return None
        if obj.data.get(PREVIEW_GEOMETRY) != geometry_fingerprint(obj.data):
            return None
        values = np.zeros(len(obj.data.polygons), bool)
        attribute.data.foreach_get("value", values)
        return values


def delete_faces(obj, mask, reference=None) -> int:
    """Delete the faces in ``mask`` (and the edges and vertices left unused).

    ``reference``: the trim's scale (:attr:`trim.TrimResult.reference`) kept for the mesh
    left, so a second geometric trim marks nothing; None for other deletions.

    One ``bmesh.ops.delete`` in C keeps every attribute, UV map and material. In Edit
    mode it works on the edit BMesh itself (no round trip through the mesh); its face
    order is the mesh's, as every step before re-entered Edit mode from the mesh. The
    calling operator's UNDO makes it one undo step. The preview's labels go too: they
    describe the mesh before.
    """
    import bmesh  # lazy: the core imports without Blender
    mask = np.asarray(mask, bool)
    count = int(mask.sum())
    mesh = obj.data
    if obj.mode == "EDIT":
        bm = bmesh.from_edit_mesh(mesh)
        _check_unchanged(obj, len(mask), len(bm.faces))
        if count:
            bmesh.ops.delete(bm, geom=_masked_faces(bm, mask), context="FACES")
            bmesh.update_edit_mesh(mesh, loop_triangles=True, destructive=True)
        _keep_reference(obj, reference)
        clear_preview(mesh)
        return count
    _check_unchanged(obj, len(mask))
    if count:
        bm = bmesh.new()
        try:
            bm.from_mesh(mesh)
            bmesh.ops.delete(bm, geom=_masked_faces(bm, mask), context="FACES")
            bm.to_mesh(mesh)
        finally:
            bm.free()
        mesh.update()
    _keep_reference(obj, reference)
    clear_preview(mesh)
    return count


def _masked_faces(bm, mask) -> list:
    """The BMesh faces where ``mask`` is True (only those are wrapped as Python objects)."""
    bm.faces.ensure_lookup_table()
    faces = bm.faces
    return [faces[i] for i in np.flatnonzero(mask).tolist()]


def object_triangles(obj):
    """(world vertices, triangles, triangle→polygon, polygon count) of a mesh object."""
    with object_mode(obj):
        triangles, triangle_polygon = mesh_triangles(obj.data)
        vertices = _world(mesh_vertices(obj.data), object_matrix(obj))
        return vertices, triangles, triangle_polygon, len(obj.data.polygons)


@dataclass
class FaceDeletion:
    """The polygons a deletion would take (``mask``) and every polygon's world area."""

    mask: np.ndarray
    area: np.ndarray

    @property
    def count(self) -> int:
        return int(self.mask.sum())

    @property
    def area_share(self) -> float:
        total = float(self.area.sum())
        return float(self.area[self.mask].sum()) / total if total > 0 else 0.0

    @property
    def is_large(self) -> bool:
        """More than half of the faces or of the area: the operators ask before that."""
        return len(self.mask) > 0 and (self.count > 0.5 * len(self.mask) or self.area_share > 0.5)

    def describe(self) -> str:
        return f"{self.count:,} of {len(self.mask):,} faces ({self.area_share:.0%} of the area)"


def outside_largest_piece(obj) -> FaceDeletion:
    """The polygons outside the largest connected piece, connected by position: a textured
    mesh split at its UV seams is still one piece (:func:`trim.largest_piece`)."""
    vertices, triangles, triangle_polygon, count = object_triangles(obj)
    if count == 0:
        return FaceDeletion(np.zeros(0, bool), np.zeros(0))
    keep = trim.largest_piece(vertices, triangles)
    area = face_geometry(vertices, triangles).areas
    return FaceDeletion(*polygon_vote(triangle_polygon, count, ~keep, area))


def keep_largest_piece(obj) -> int:
    """Delete every face outside the largest connected piece; returns the count deleted."""
    return delete_faces(obj, outside_largest_piece(obj).mask)


def long_polygons(obj, max_length: float) -> tuple[FaceDeletion, float]:
    """The polygons with an edge longer than ``max_length`` (world units; 0 means
    automatic: the long-face factor × the median longest edge), and that length."""
    vertices, triangles, triangle_polygon, count = object_triangles(obj)
    if count == 0:
        return FaceDeletion(np.zeros(0, bool), np.zeros(0)), max_length
    geometry = face_geometry(vertices, triangles)
    if max_length <= 0:
        max_length = trim.TrimOptions().long_edge_factor * float(np.median(geometry.longest_edges))
    # A polygon is long when any of its triangles is (bincount: ufunc.at is a Python-speed loop).
    mask = np.bincount(triangle_polygon, weights=geometry.longest_edges > max_length, minlength=count) > 0
    area = np.bincount(triangle_polygon, weights=geometry.areas, minlength=count)
    return FaceDeletion(mask, area), max_length


def remove_long_faces(obj, max_length: float) -> tuple[int, float]:
    """Delete the faces :func:`long_polygons` finds. Returns (count, length)."""
    deletion, max_length = long_polygons(obj, max_length)
    return delete_faces(obj, deletion.mask), max_length


def trim_object(obj, points_obj=None, options=None, progress=None, camera_objects=None) -> dict:
    """Gather, classify, preview and delete: the CLI's one call. Returns the figures."""
    use_cameras = options.use_cameras if options is not None else True
    data = gather(obj, points_obj, use_cameras, camera_objects)
    result = classify(data, options, progress)
    apply_result(obj, result)
    summary = result.summary()
    summary.update(object=obj.name, points_object=data.points_name,
                   cameras=len(data.cameras) if data.cameras is not None else 0)
    return summary
