"""From a reconstructed COLMAP workspace to a textured mesh, on the CPU.

    workspace/meshed-poisson.ply      Poisson mesh (extrapolated: the cocoon is kept
                                      for trimming), vertex colours, density "value"
    workspace/textured/textured.obj   the mesh with UVs, .mtl and atlas pages

The mesh is made from the fused dense cloud (``dense/fused.ply``, the dense stage's
output) when the workspace has one, else from the sparse points, and the result says
which (``mesh_source``): a sparse cloud has a few thousand points per photo where a
depth map has hundreds of thousands, and only the dense one has the scene's shape.

The textured mesh is trimmed first (:mod:`uw_addon.trim`, against the same points and
the cameras), so no atlas space is spent on the cocoon; the untrimmed Poisson mesh
stays in the workspace for anyone who wants to trim by hand.

The undistorted model (``dense/sparse`` + ``dense/images``, pinhole cameras) is
preferred when the workspace has it, because texturing samples photos through a
pinhole projection; a distorted sparse model falls back to its pinhole part.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..geometry.camera import cameras_from_model
from ..geometry.mesh import compact
from ..io.colmap import read_model
from ..io.ply import read_ply, write_ply
from ..io.workspace import WorkspaceError, locate
from ..progress import null_progress
from ..trim.cocoon import TrimOptions, classify
from .meshing import MeshOptions, mesh_from_cloud, mesh_from_model, simplify
from .texture import TextureOptions, texture_mesh, write_obj
from ..options import option


@dataclasses.dataclass
class SurfaceOptions:
    mesh: MeshOptions = dataclasses.field(default_factory=MeshOptions)
    texture: TextureOptions = dataclasses.field(default_factory=TextureOptions)
    texture_mesh: bool = True
    trim: TrimOptions | None = dataclasses.field(default_factory=TrimOptions)  # None: keep the cocoon
    use_dense: bool = True          # mesh the fused dense cloud when the workspace has one
    max_faces: int | None = option(None, "simplify the trimmed mesh to about this many faces (unset: keep all)",
                                   low=4, metavar="N")

class SurfaceError(Exception):
    pass


def find_model(workspace: Path):
    """(model folder, images folder, undistorted?) of a workspace: the undistorted dense/ model
    when it is there with its photos, else the sparse one."""
    try:
        location = locate(workspace, prefer_undistorted=True)
    except WorkspaceError as error:
        raise SurfaceError(str(error)) from None
    undistorted = location.model_dir.relative_to(location.root).parts[:1] == ("dense",)
    return location.model_dir, location.images_dir or Path(workspace) / "images", undistorted


def fused_cloud(workspace) -> Path | None:
    """The workspace's fused dense cloud (COLMAP's place for it: ``dense/fused.ply``), if any."""
    workspace = Path(workspace)
    for path in (workspace / "dense" / "fused.ply", workspace / "dense" / "0" / "fused.ply",
                 workspace / "fused.ply"):
        if path.is_file():
            return path
    return None


def mesh_workspace(workspace, options: MeshOptions | None = None, use_dense: bool = True,
                   progress=None) -> dict:
    """Poisson-mesh the workspace into ``meshed-poisson.ply``: its fused dense cloud when it has
    one (and ``use_dense``), else its sparse points. The figures say which (``mesh_source``)."""
    return _mesh_workspace(workspace, options, use_dense, progress)[0]


def _mesh_workspace(workspace, options, use_dense, progress):
    """(figures, the mesh, the points it was made from): the caller trims against those points
    without reading the cloud or the mesh again (a fused cloud has millions of points)."""
    options = options or MeshOptions()
    progress = progress or null_progress()
    workspace = Path(workspace)
    mesh_path = workspace / "meshed-poisson.ply"
    fused = fused_cloud(workspace) if use_dense else None
    warnings = []
    if fused is not None:
        progress.update(0.0, f"meshing the fused dense points (Poisson, depth {options.depth})")
        cloud = read_ply(fused)
        mesh_from_cloud(cloud, mesh_path, options, progress)
        points = cloud.vertices
    else:
        model, _images, _undistorted = find_model(workspace)
        progress.update(0.0, "meshing the sparse points (Poisson)")
        sparse = read_model(model)
        mesh_from_model(sparse, mesh_path, options, progress)
        points = sparse.points.xyz
        if use_dense:
            warnings.append(f"{workspace}: no fused dense cloud (dense/fused.ply); meshed the sparse points, "
                            "which lack the scene's shape: run the dense stage first")
    mesh = read_ply(mesh_path)
    figures = {"mesh": str(mesh_path), "mesh_source": "dense" if fused is not None else "sparse",
               "fused_ply": str(fused) if fused is not None else None, "mesh_vertices": int(len(mesh.vertices)),
               "mesh_faces": int(len(mesh.faces) if mesh.faces is not None else 0), "warnings": warnings}
    return figures, mesh, points


def run_surface(workspace, options: SurfaceOptions | None = None, progress=None, images_dir=None) -> dict:
    """Mesh the workspace's points with Poisson, trim and texture the mesh from its photos."""
    options = options or SurfaceOptions()
    progress = progress or null_progress()
    workspace = Path(workspace)
    model, found_images, undistorted = find_model(workspace)
    images_dir = Path(images_dir) if images_dir and not undistorted else found_images
    result, mesh, support = _mesh_workspace(workspace, options.mesh, options.use_dense, progress.sub(0.0, 0.3))
    result["undistorted"] = undistorted
    if not undistorted:
        result["warnings"].append(
            f"{model}: no undistorted model; texturing uses the cameras' pinhole part only")
    if not options.texture_mesh:
        progress.update(1.0, "mesh written")
        return result
    sparse = read_model(model)
    cameras = cameras_from_model(sparse, images_dir)
    if not cameras:
        raise SurfaceError(f"{images_dir}: none of the model's photos were found here; cannot texture")
    vertices, faces = mesh.vertices, mesh.faces[:, :3]
    colours = mesh.colors[:, :3] if mesh.colors is not None else None  # the fused points', per vertex
    if options.trim is not None:
        progress.update(0.3, "trimming the cocoon before texturing")
        trimmed = classify(vertices, faces, support, cameras, mesh.attributes.get("value"),
                           options.trim, progress.sub(0.3, 0.4))
        result.update(trimmed.summary())
        result["warnings"] += trimmed.warnings
        kept = faces[~trimmed.cocoon]
        colours = colours[np.unique(kept.ravel())] if colours is not None else None  # compact's order
        vertices, faces = compact(vertices, kept)
    if options.max_faces and len(faces) > options.max_faces:
        progress.update(0.4, f"simplifying {len(faces):,} faces to about {options.max_faces:,}")
        trimmed_ply = write_ply(workspace / "meshed-trimmed.ply", vertices, faces, colors=colours)
        simplified = read_ply(simplify(trimmed_ply, workspace / "meshed-simplified.ply", options.max_faces,
                                       len(faces)))
        vertices, faces = simplified.vertices, simplified.faces[:, :3]
        colours = simplified.colors[:, :3] if simplified.colors is not None else None
        result["simplified_faces"] = int(len(faces))
    textured = texture_mesh(vertices, faces, cameras, options.texture, progress.sub(0.4, 0.95), colours)
    obj = write_obj(textured, workspace / "textured", "textured", options.texture.image_format)
    result.update({"textured_mesh": str(obj), "texture_pages": len(textured.pages),
                   "faces_without_photo": int((textured.face_camera < 0).sum()),
                   "faces_filled_from_neighbours": textured.faces_filled})
    result["warnings"] += textured.warnings
    progress.update(1.0, "textured mesh written")
    return result
