"""A synthetic survey with a known true surface, for the cocoon tests and bench.

A wreck-like hull (steep sides, a cabin, a broken notch) sits on an undulating
seabed. Only a ragged patch around it is "surveyed": its surface is sampled
into points with normals, with noise, and meshed by real Poisson (pycolmap),
which closes the open patch into a bubble: the cocoon. Each face is labelled
by the distance from its centroid to the TRUE surface (a dense sample of the
surveyed heightfield), independently of the trimming code.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

# Surveyed footprint: an ellipse with a ragged rim (metres).
RX, RY = 9.0, 6.0


def height(x, y):
    """The seabed and the wreck on it, as a height field."""
    seabed = 0.15 * np.sin(0.5 * x) * np.cos(0.4 * y) + 0.05 * np.sin(1.3 * x + 0.7 * y)

    def step(s, width=0.12):  # a steep but smooth wall
        return 0.5 * (1 + np.tanh(s / width))

    hull_r = (np.abs(x) / 4.0) ** 3 + (np.abs(y) / 1.2) ** 2
    hull = 1.5 * step(1 - hull_r, 0.15)
    cabin = 0.9 * step(0.7 - np.abs(x + 1.5)) * step(0.6 - np.abs(y))
    notch = -0.8 * step(0.35 - np.abs(x - 2.0)) * step(1 - hull_r, 0.15)
    return seabed + hull + cabin + notch


def in_footprint(x, y):
    angle = np.arctan2(y, x)
    rim = 1 + 0.08 * np.sin(5 * angle) + 0.05 * np.cos(11 * angle + 1)
    return (x / RX) ** 2 + (y / RY) ** 2 < rim ** 2


def sample_surface(count, cell, rng):
    """``count`` points uniform by area on the surveyed surface, with unit normals."""
    xs = np.arange(-RX * 1.2, RX * 1.2, cell)
    ys = np.arange(-RY * 1.2, RY * 1.2, cell)
    gx, gy = np.meshgrid(xs, ys)
    gz = height(gx, gy)
    grid = np.stack([gx, gy, gz], -1)
    a, b, c, d = grid[:-1, :-1], grid[:-1, 1:], grid[1:, 1:], grid[1:, :-1]
    tri = np.concatenate([np.stack([a, b, c], -2).reshape(-1, 3, 3),
                          np.stack([a, c, d], -2).reshape(-1, 3, 3)])
    centre = tri.mean(axis=1)
    tri = tri[in_footprint(centre[:, 0], centre[:, 1])]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(normal, axis=1)
    pick = rng.choice(len(tri), count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    t = tri[pick]
    points = t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])
    normals = normal[pick] / (2 * area[pick, None])
    return points, normals, float(area.sum())


@dataclass
class Scene:
    points: np.ndarray     # (K,3) noisy support points
    normals: np.ndarray
    vertices: np.ndarray   # Poisson mesh
    triangles: np.ndarray
    density: np.ndarray    # per-vertex Poisson density
    truth_distance: np.ndarray  # per face: centroid distance to the true surface
    truth_cocoon: np.ndarray    # per face: the independent label
    tolerance: float
    cameras: list          # uw_addon.geometry.camera.Camera
    noise: float
    spacing: float


def survey_cameras(step=2.0, altitude=3.0, size=(1000, 750), focal=800.0):
    """A lawn-mower pattern of downward cameras over the footprint (COLMAP convention)."""
    from uw_addon.geometry.camera import Camera, intrinsics
    xs = np.arange(-RX, RX + 1e-9, step)
    ys = np.arange(-RY, RY + 1e-9, step)
    gx, gy = [g.ravel() for g in np.meshgrid(xs, ys)]
    keep = in_footprint(gx, gy)
    gx, gy = gx[keep], gy[keep]
    centres = np.stack([gx, gy, np.full_like(gx, altitude + 1.0)], 1)
    # Looking down -z: camera x = world x, camera y = -world y, camera z = -world z.
    R = np.tile(np.diag([1.0, -1.0, -1.0]), (len(gx), 1, 1))
    t = -np.einsum("nij,nj->ni", R, centres)
    K = intrinsics(focal, focal, size[0] / 2, size[1] / 2)
    return [Camera(K, r, tt, size[0], size[1]) for r, tt in zip(R, t)]


def poisson(points, normals, workdir, depth):
    """Real screened Poisson (pycolmap, through the project's meshing core), cocoon kept."""
    from uw_addon.io.ply import read_ply
    from uw_addon.surface.meshing import MeshOptions, poisson_mesh
    path = poisson_mesh(points, normals, None, Path(workdir) / "poisson.ply", MeshOptions(depth=depth))
    ply = read_ply(path)
    return ply.vertices, ply.faces.astype(np.int64), ply.attributes["value"]


def make_scene(workdir, noise=0.006, count=60_000, depth=8, seed=0, truth_cell=0.02,
               cameras=True):
    rng = np.random.default_rng(seed)
    points, normals, area = sample_surface(count, 0.05, rng)
    spacing = float(np.sqrt(area / count))
    noisy = points + rng.normal(0, noise, (count, 1)) * normals
    # Normals from a real pipeline are a few degrees off, more with more noise.
    tilted = normals + rng.normal(0, 0.05 + 2 * noise, normals.shape)
    tilted /= np.linalg.norm(tilted, axis=1, keepdims=True)
    vertices, triangles, density = poisson(noisy, tilted, workdir, depth)
    from scipy.spatial import cKDTree
    truth, _, _ = sample_surface(int(area / truth_cell ** 2), 0.05, np.random.default_rng(seed + 1))
    centroids = vertices[triangles].mean(axis=1)
    distance, _ = cKDTree(truth).query(centroids, workers=-1)
    # A face is true surface within a few noise widths or point spacings of it.
    tolerance = max(4 * noise, 4 * spacing)
    return Scene(noisy, tilted, vertices, triangles, density, distance, distance > tolerance,
                 tolerance, survey_cameras() if cameras else None, noise, spacing)


def area_scores(truth_cocoon, removed, areas):
    """Area-weighted precision and recall of the removed faces, and kept true-surface area."""
    tp = areas[removed & truth_cocoon].sum()
    precision = tp / max(areas[removed].sum(), 1e-300)
    recall = tp / max(areas[truth_cocoon].sum(), 1e-300)
    kept_surface = areas[~removed & ~truth_cocoon].sum() / max(areas[~truth_cocoon].sum(), 1e-300)
    return float(precision), float(recall), float(kept_surface)


def grid(n, size=1.0, z=0.0):
    """A flat square of (n-1)² quads as triangles."""
    xs, ys = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    vertices = np.stack([xs.ravel(), ys.ravel(), np.full(n * n, z)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    return vertices, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def split_at_seams(vertices, triangles, chart):
    """The mesh as a texture atlas leaves it: one copy of a vertex per chart using it
    (``chart`` a chart number per triangle), so charts share positions, not indices."""
    keys = np.stack([triangles.ravel(), np.repeat(chart, 3)], 1)
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    return vertices[unique[:, 0]], inverse.reshape(triangles.shape)


def seam_split_model():
    """A 20x20-quad square cut into four charts of a quarter each (and one chart of two
    triangles), split at the seams as a textured mesh is, plus two small islands far away.
    Returns (vertices, triangles, number of the square's triangles)."""
    big_v, big_t = grid(21)
    centroids = big_v[big_t].mean(axis=1)
    chart = 2 * (centroids[:, 0] > 0.5) + (centroids[:, 1] > 0.5)
    chart[:2] = 4  # a tiny chart: not a loose piece either
    vertices, triangles = split_at_seams(big_v, big_t, chart)
    for offset in (5.0, 7.0):
        small_v, small_t = grid(3, size=0.2, z=offset)
        triangles = np.vstack([triangles, small_t + len(vertices)])
        vertices = np.vstack([vertices, small_v])
    return vertices, triangles, len(big_t)


def blender_camera(bpy, name, R, t, focal, width, height):
    """A Blender camera object with the COLMAP pose/intrinsics and the importer's properties."""
    data = bpy.data.cameras.new(name)
    data.sensor_fit = "AUTO"
    data.sensor_width = 36.0
    size = max(width, height)
    data.lens = focal / size * 36.0
    cam = bpy.data.objects.new(name, data)
    rotation = R.T @ np.diag([1.0, -1.0, -1.0])  # Blender looks down -Z, +Y up
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = -R.T @ t
    from mathutils import Matrix  # a plain nested list would be read column-major
    cam.matrix_world = Matrix(matrix.tolist())
    cam["uw_role"] = "camera"
    cam["colmap_image_name"] = f"{name}.jpg"
    cam["colmap_width"], cam["colmap_height"] = int(width), int(height)
    return cam


def blender_scene(bpy, scene: Scene, name="survey", with_points=True, with_cameras=True):
    """The importer's layout: a collection with uw_source, the mesh, the cloud, the cameras."""
    from uw_addon.blender.mesh import mesh_from_arrays
    collection = bpy.data.collections.new(name)
    collection["uw_source"] = f"/data/{name}"
    bpy.context.scene.collection.children.link(collection)
    mesh = bpy.data.objects.new(f"{name}_mesh", mesh_from_arrays(
        f"{name}_mesh", scene.vertices, scene.triangles,
        point_attributes={"density": scene.density}))
    mesh["uw_role"] = "mesh"
    collection.objects.link(mesh)
    if with_points:
        points = bpy.data.objects.new(f"{name}_points", mesh_from_arrays(f"{name}_points", scene.points))
        points["uw_role"] = "points"
        collection.objects.link(points)
    if with_cameras and scene.cameras is not None:
        for j, c in enumerate(scene.cameras):
            collection.objects.link(blender_camera(bpy, f"{name}_cam{j:03d}", c.R, c.t, c.fx, c.width, c.height))
    bpy.context.view_layer.objects.active = mesh
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj is mesh)
    return mesh


@pytest.fixture(scope="session")
def survey(tmp_path_factory):
    """A small wreck survey meshed by real Poisson (the cocoon is real), low noise."""
    return make_scene(tmp_path_factory.mktemp("survey"), noise=0.006, count=20_000, depth=7,
                         truth_cell=0.04)


@pytest.fixture(scope="session")
def noisy_survey(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("noisy"), noise=0.03, count=20_000, depth=7,
                         truth_cell=0.04, seed=3)
