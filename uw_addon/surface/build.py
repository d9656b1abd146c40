"""From a reconstructed COLMAP workspace to a textured mesh, on the CPU.

    workspace/meshed-poisson.ply      Poisson mesh (extrapolated: the cocoon is kept
                                      for trimming), vertex colours, density "value"
    workspace/textured/textured.obj   the mesh with UVs, .mtl and atlas pages

The textured mesh is trimmed first (:mod:`uw_addon.trim`, against the model's
points and cameras), so no atlas space is spent on the cocoon; the untrimmed
Poisson mesh stays in the workspace for anyone who wants to trim by hand.

The undistorted model (``dense/sparse`` + ``dense/images``, pinhole cameras) is
preferred when the workspace has it, because texturing samples photos through a
pinhole projection; a distorted sparse model falls back to its pinhole part.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..geometry.camera import cameras_from_model
from ..geometry.mesh import compact
from ..io.colmap import read_model
from ..io.ply import read_ply
from ..io.workspace import WorkspaceError, locate
from ..progress import null_progress
from ..trim.cocoon import TrimOptions, classify
from .meshing import MeshOptions, mesh_from_model
from .texture import TextureOptions, texture_mesh, write_obj


@dataclasses.dataclass
class SurfaceOptions:
    mesh: MeshOptions = dataclasses.field(default_factory=MeshOptions)
    texture: TextureOptions = dataclasses.field(default_factory=TextureOptions)
    texture_mesh: bool = True
    trim: TrimOptions | None = dataclasses.field(default_factory=TrimOptions)  # None: keep the cocoon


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


def build_surface(workspace, options: SurfaceOptions | None = None, progress=None, images_dir=None) -> dict:
    """Mesh the workspace's points with Poisson and texture the mesh from its photos."""
    options = options or SurfaceOptions()
    progress = progress or null_progress()
    workspace = Path(workspace)
    model, found_images, undistorted = find_model(workspace)
    images_dir = Path(images_dir) if images_dir and not undistorted else found_images
    mesh_path = workspace / "meshed-poisson.ply"
    progress.update(0.0, "meshing the reconstructed points (Poisson)")
    sparse = read_model(model)
    mesh_from_model(sparse, mesh_path, options.mesh, progress.sub(0.0, 0.3))
    mesh = read_ply(mesh_path)
    result = {"mesh": str(mesh_path), "mesh_vertices": int(len(mesh.vertices)),
              "mesh_faces": int(len(mesh.faces) if mesh.faces is not None else 0),
              "undistorted": undistorted, "warnings": []}
    if not undistorted:
        result["warnings"].append(
            f"{model}: no undistorted model; texturing uses the cameras' pinhole part only")
    if not options.texture_mesh:
        progress.update(1.0, "mesh written")
        return result
    cameras = cameras_from_model(sparse, images_dir)
    if not cameras:
        raise SurfaceError(f"{images_dir}: none of the model's photos were found here; cannot texture")
    vertices, faces = mesh.vertices, mesh.faces[:, :3]
    if options.trim is not None:
        progress.update(0.3, "trimming the cocoon before texturing")
        trimmed = classify(vertices, faces, sparse.points.xyz, cameras, mesh.attributes.get("value"),
                           options.trim, progress.sub(0.3, 0.4))
        result.update(trimmed.summary())
        result["warnings"] += trimmed.warnings
        vertices, faces = compact(vertices, faces[~trimmed.cocoon])
    textured = texture_mesh(vertices, faces, cameras, options.texture, progress.sub(0.4, 0.95))
    obj = write_obj(textured, workspace / "textured", "textured", options.texture.image_format)
    result.update({"textured_mesh": str(obj), "texture_pages": len(textured.pages),
                   "faces_without_photo": int((textured.face_camera < 0).sum())})
    progress.update(1.0, "textured mesh written")
    return result
