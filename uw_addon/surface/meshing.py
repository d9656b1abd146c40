"""A mesh from a sparse or fused point cloud on the CPU: normals, then Poisson.

pycolmap's dense stereo needs CUDA, which these machines do not have; Poisson
meshing runs on the CPU. Poisson extrapolates (it closes holes), which wraps the
model in excess geometry: the cocoon that :mod:`uw_addon.trim` removes. We keep
that on purpose and keep the per-vertex density (PLY property ``value``), with a
tiny ``trim``: COLMAP's defaults (depth 13, trim 10) gave an EMPTY mesh on a
15k-point cloud, because ``trim`` is an absolute octree-depth density.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..deps import pycolmap as _pycolmap
from ..io.files import atomic_path
from ..io.ply import read_ply, write_ply
from ..options import option


@dataclasses.dataclass
class MeshOptions:
    depth: int = option(9, "Poisson octree depth: 2^depth cells across the scene (each step about 4x the "
                           "faces)", low=1, high=16, panel="main", label="Mesh Depth", flag="--mesh-depth")
    point_weight: float = option(1.0, "Poisson screening weight (larger follows the points more closely)",
                                 low=0.0, flag="--mesh-point-weight")
    trim: float = option(1e-3, "Poisson density trim; tiny on purpose (keeps the extrapolated cocoon, which "
                               "the trim stage removes)", low=0.0, flag="--mesh-trim")
    normal_neighbours: int = option(16, "neighbours for each point's PCA normal", low=3,
                                    flag="--mesh-normal-neighbours")
    # why: docs/decisions/poisson-one-thread.md
    max_threads: int = option(1, "threads for Poisson meshing (-1: all cores; one thread gives the same mesh "
                                 "every run)", low=-1, flag="--mesh-max-threads")

class MeshingError(Exception):
    pass


def estimate_normals(points: np.ndarray, viewpoints: np.ndarray, neighbours: int = 16) -> np.ndarray:
    """Unit normals from a PCA of each point's neighbours, turned towards the nearest viewpoint.

    ``viewpoints`` are camera centres: a surface seen by a camera faces it, which
    fixes the sign that PCA leaves open.
    """
    from scipy.spatial import cKDTree  # lazy: heavy (scipy), not needed by --help
    points = np.asarray(points, np.float64)
    k = int(min(max(neighbours, 3), len(points)))
    _, index = cKDTree(points).query(points, k=k)
    local = points[index] - points[index].mean(axis=1, keepdims=True)
    covariance = np.einsum("nki,nkj->nij", local, local)
    _, vectors = np.linalg.eigh(covariance)
    normals = vectors[:, :, 0]  # smallest eigenvalue's vector
    _, nearest = cKDTree(np.asarray(viewpoints, np.float64)).query(points)
    to_camera = viewpoints[nearest] - points
    flip = np.einsum("ij,ij->i", normals, to_camera) < 0
    normals[flip] *= -1
    return normals.astype(np.float32)


def poisson_mesh(points, normals, colors, output_ply, options: MeshOptions | None = None, progress=None) -> Path:
    """Poisson-mesh oriented points into ``output_ply`` (vertex colours and density kept)."""
    options = options or MeshOptions()
    pycolmap = _pycolmap()
    output_ply = Path(output_ply)
    if len(points) < 10:
        raise MeshingError(f"{output_ply}: only {len(points)} points: too few to mesh")
    if progress is not None:
        progress.update(0.05, "writing oriented points")
    source = output_ply.with_name(output_ply.stem + "-input.ply")
    write_ply(source, points, normals=normals, colors=colors)
    poisson_options = pycolmap.PoissonMeshingOptions()
    poisson_options.depth = options.depth
    poisson_options.point_weight = options.point_weight
    poisson_options.trim = options.trim
    poisson_options.num_threads = options.max_threads
    if progress is not None:
        progress.update(0.1, f"Poisson meshing (depth {options.depth})")
    try:
        with atomic_path(output_ply) as tmp:
            pycolmap.poisson_meshing(str(source), str(tmp), poisson_options)
            if not tmp.exists() or tmp.stat().st_size == 0:
                raise MeshingError(f"{output_ply}: Poisson meshing produced no mesh")
    finally:
        source.unlink(missing_ok=True)
    if progress is not None:
        progress.update(1.0, "mesh written")
    return output_ply


def mesh_from_model(model, output_ply, options: MeshOptions | None = None, progress=None) -> Path:
    """Poisson mesh of a COLMAP model's points (:class:`uw_addon.io.colmap.Model`, already read),
    normals faced towards its cameras."""
    options = options or MeshOptions()
    points = model.points
    if len(points.xyz) < 10:
        raise MeshingError(f"{model.path}: the model has {len(points.xyz)} points: too few to mesh")
    centres = np.array([image.center for image in model.images.values()], np.float64)
    normals = estimate_normals(points.xyz, centres, options.normal_neighbours)
    return poisson_mesh(points.xyz, normals, points.rgb, output_ply, options, progress)


def mesh_from_fused(fused_ply, output_ply, options: MeshOptions | None = None, progress=None) -> Path:
    """Poisson mesh of a fused dense cloud (COLMAP's ``fused.ply``: positions, normals, colours).

    Fusion writes each point's normal from the depth maps' normals, oriented towards the
    cameras that saw it, so no normal estimation is needed; a cloud without normals (another
    tool's) has them estimated, turned away from the cloud's centre."""
    return mesh_from_cloud(read_ply(fused_ply), output_ply, options, progress)


def mesh_from_cloud(cloud, output_ply, options: MeshOptions | None = None, progress=None) -> Path:
    """:func:`mesh_from_fused` of a cloud already read (a :class:`~uw_addon.io.ply.PlyMesh`)."""
    options = options or MeshOptions()
    if len(cloud.vertices) < 10:
        raise MeshingError(f"{cloud.path}: {len(cloud.vertices)} fused points: too few to mesh")
    normals = cloud.normals
    if normals is None or not np.isfinite(normals).all():
        centre = cloud.vertices.mean(axis=0)
        viewpoints = centre + 10 * (cloud.vertices - centre)
        normals = estimate_normals(cloud.vertices, viewpoints, options.normal_neighbours)
    colors = cloud.colors[:, :3] if cloud.colors is not None else None
    return poisson_mesh(cloud.vertices, normals, colors, output_ply, options, progress)


def simplify(input_ply, output_ply, max_faces: int, faces: int) -> Path:
    """COLMAP's quadric-error decimation of a PLY mesh down to about ``max_faces`` (colours
    interpolated); the per-vertex density does not survive it, so trim first."""
    pycolmap = _pycolmap()
    options = pycolmap.MeshSimplificationOptions()
    options.target_face_ratio = float(min(1.0, max_faces / max(faces, 1)))
    with atomic_path(output_ply) as tmp:
        pycolmap.simplify_mesh(str(input_ply), str(tmp), options)
    return Path(output_ply)
