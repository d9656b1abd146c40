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
    truth_distance: np.ndarray  # per face: centroid distance to the true surface (sheets: in tolerances)
    truth_cocoon: np.ndarray    # per face: the independent label
    tolerance: float
    cameras: list          # uw_addon.geometry.camera.Camera
    noise: float
    spacing: float


def survey_cameras(step=2.0, altitude=3.0, size=(1000, 750), focal=800.0, extent=(RX, RY),
                   inside=in_footprint):
    """A lawn-mower pattern of downward cameras over the footprint (COLMAP convention)."""
    from uw_addon.geometry.camera import Camera, intrinsics
    xs = np.arange(-extent[0], extent[0] + 1e-9, step)
    ys = np.arange(-extent[1], extent[1] + 1e-9, step)
    gx, gy = [g.ravel() for g in np.meshgrid(xs, ys)]
    keep = inside(gx, gy)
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


# A hull standing on a seabed over a gap: the sheets case. The hull (a rounded box,
# deck and walls) stands 0.35 m above the seabed on one side and 0.9 m on the other, on
# nothing the cameras see; the seabed under it and in a 0.25 m shadow around it is
# unseen too. Points sample the seen seabed and the hull only; real Poisson then
# bridges the hull's lower edge and the seabed's with a skirt of sheets, and closes
# the surveyed patch with a curtain hanging from its rim. Lengths at size 1 (metres).
SHEETS_RX, SHEETS_RY = 4.5, 3.5       # surveyed footprint (ragged ellipse)
HULL_L, HULL_W = 2.2, 1.0             # hull half-length and half-width (superellipse, power 4)
HULL_GAP = (0.35, 0.9)                # hull bottom above the seabed, from -y to +y
HULL_SHADOW = 0.25                    # unseen seabed around the hull


def sheets_seabed(x, y):
    return 0.1 * np.sin(0.7 * x) * np.cos(0.5 * y) + 0.03 * np.sin(1.9 * x + 1.1 * y)


def _hull_bottom(x, y):
    side = (np.clip(y / HULL_W, -1, 1) + 1) / 2
    return sheets_seabed(0.0, 0.0) + HULL_GAP[0] + (HULL_GAP[1] - HULL_GAP[0]) * side


def _hull_top(x, y):
    return _hull_bottom(x, y) + 1.0 + 0.1 * (1 - (x / HULL_L) ** 2)


def sheets_footprint(x, y):
    angle = np.arctan2(y, x)
    rim = 1 + 0.08 * np.sin(5 * angle) + 0.05 * np.cos(11 * angle + 1)
    return (x / SHEETS_RX) ** 2 + (y / SHEETS_RY) ** 2 < rim ** 2


def _grid_triangles(grid):
    a, b, c, d = grid[:-1, :-1], grid[:-1, 1:], grid[1:, 1:], grid[1:, :-1]
    return np.concatenate([np.stack([a, b, c], -2).reshape(-1, 3, 3),
                           np.stack([a, c, d], -2).reshape(-1, 3, 3)])


def sheets_true_surfaces(cell=0.02):
    """The surfaces the survey sees, as fine triangles (outward winding, size 1):
    (seen seabed, hull deck and walls)."""
    xs = np.arange(-SHEETS_RX * 1.2, SHEETS_RX * 1.2, cell)
    ys = np.arange(-SHEETS_RY * 1.2, SHEETS_RY * 1.2, cell)
    gx, gy = np.meshgrid(xs, ys)
    seabed = _grid_triangles(np.stack([gx, gy, sheets_seabed(gx, gy)], -1))
    x, y = seabed.mean(axis=1)[:, :2].T
    shadow = (np.abs(x) / (HULL_L + HULL_SHADOW)) ** 4 + (np.abs(y) / (HULL_W + HULL_SHADOW)) ** 4 < 1
    seabed = seabed[sheets_footprint(x, y) & ~shadow]
    deck = _grid_triangles(np.stack([gx, gy, _hull_top(gx, gy)], -1))
    x, y = deck.mean(axis=1)[:, :2].T
    deck = deck[(x / HULL_L) ** 4 + (y / HULL_W) ** 4 < 1]
    around = np.linspace(-np.pi, np.pi, int(2 * np.pi * (HULL_L + HULL_W) / cell))
    ox = HULL_L * np.sign(np.cos(around)) * np.abs(np.cos(around)) ** 0.5
    oy = HULL_W * np.sign(np.sin(around)) * np.abs(np.sin(around)) ** 0.5
    up = np.linspace(0, 1, int(1.4 / cell) + 2)[:, None]
    bottom, top = _hull_bottom(ox, oy), _hull_top(ox, oy)
    walls = _grid_triangles(np.stack([np.broadcast_to(ox, up.shape[:1] + ox.shape),
                                      np.broadcast_to(oy, up.shape[:1] + oy.shape),
                                      bottom + up * (top - bottom)], -1))
    return seabed, np.concatenate([deck, walls])


def _sample_triangles(triangles, count, rng):
    """``count`` points uniform by area on ``triangles`` (T,3,3), with unit normals; and the area."""
    normal = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    area = 0.5 * np.linalg.norm(normal, axis=1)
    pick = rng.choice(len(triangles), count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    t = triangles[pick]
    points = t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])
    return points, normal[pick] / (2 * area[pick, None]), float(area.sum())


def make_sheets_scene(workdir, size=1.0, count=150_000, depth=9, noise=0.004, sparse=1.0,
                      seed=0, truth_cell=0.008, face_samples=16, cameras=True):
    """The sheets case meshed by real Poisson, each face labelled by its whole area.

    ``size`` scales every length; ``sparse``: the seabed's point spacing over the hull's.
    A face is spurious when more than half of ``face_samples`` random points on it lie
    farther from the true surfaces than the tolerance of the nearest one (4 noise widths
    or 4 of its design point spacings). ``truth_distance`` is each face's median sample
    distance in those tolerances; ``tolerance`` the hull's, in metres; ``spacing`` the
    seabed's and the hull's design spacings.
    """
    from scipy.spatial import cKDTree

    from uw_addon.geometry.mesh import sample_faces
    rng = np.random.default_rng(seed)
    parts = [t * size for t in sheets_true_surfaces()]
    areas = np.array([_sample_triangles(t, 1, rng)[2] for t in parts])
    weight = areas / np.array([sparse ** 2, 1.0])
    counts = np.maximum(np.round(count * weight / weight.sum()).astype(int), 10)
    spacings = np.sqrt(areas / counts)
    drawn = [_sample_triangles(t, c, rng) for t, c in zip(parts, counts)]
    points = np.concatenate([d[0] for d in drawn])
    normals = np.concatenate([d[1] for d in drawn])
    noisy = points + rng.normal(0, noise, (len(points), 1)) * normals
    tilted = normals + rng.normal(0, 0.05 + 2 * noise, normals.shape)
    tilted /= np.linalg.norm(tilted, axis=1, keepdims=True)
    vertices, triangles, density = poisson(noisy, tilted, workdir, depth)
    truth, tolerance = [], []
    for j, (t, area) in enumerate(zip(parts, areas)):
        dense = _sample_triangles(t, int(area / truth_cell ** 2), np.random.default_rng(seed + 1 + j))[0]
        truth.append(dense)
        tolerance.append(np.full(len(dense), max(4 * noise, 4 * spacings[j])))
    truth, tolerance = np.concatenate(truth), np.concatenate(tolerance)
    where = sample_faces(vertices, triangles, face_samples, seed + 7)
    distance, nearest = cKDTree(truth).query(where, workers=-1)
    relative = (distance / tolerance[nearest]).reshape(face_samples, -1)
    shots = None
    if cameras:
        shots = survey_cameras(step=1.5 * size, altitude=4.0 * size - 1.0, extent=(SHEETS_RX * size, SHEETS_RY * size),
                               inside=lambda x, y: sheets_footprint(x / size, y / size))
    return Scene(noisy, tilted, vertices, triangles, density, np.median(relative, axis=0),
                 (relative > 1).mean(axis=0) > 0.5, float(tolerance[-1]), shots, noise,
                 float(np.sqrt(areas.sum() / counts.sum())))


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


@pytest.fixture(scope="session")
def sheets_survey(tmp_path_factory):
    """The sheets case at half size: 12k points, Poisson depth 7 (about 30k faces)."""
    return make_sheets_scene(tmp_path_factory.mktemp("sheets"), size=0.5, count=12_000, depth=7,
                             noise=0.003)
