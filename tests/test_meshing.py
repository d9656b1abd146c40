"""CPU meshing: oriented normals, and a Poisson surface on the true shape."""

import numpy as np

from uw_addon.meshing import MeshOptions, estimate_normals, poisson_mesh


def read_ply_vertices(path):
    """Minimal reader for the binary PLY COLMAP writes (x, y, z first), for this check only."""
    data = open(path, "rb").read()
    header, body = data.split(b"end_header\n", 1)
    lines = header.decode().splitlines()
    count = int(next(l for l in lines if l.startswith("element vertex")).split()[-1])
    props = []
    for line in lines:
        if line.startswith("element face"):
            break
        if line.startswith("property"):
            props.append(line.split()[1])
    sizes = {"float": 4, "uchar": 1, "double": 8}
    stride = sum(sizes[p] for p in props)
    raw = np.frombuffer(body[:count * stride], np.uint8).reshape(count, stride)
    return np.frombuffer(raw[:, :12].tobytes(), "<f4").reshape(count, 3)


def test_normals_face_the_cameras_and_the_true_surface():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(5000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    cameras = np.array([[3, 0, 0], [-3, 0, 0], [0, 3, 0], [0, -3, 0], [0, 0, 3], [0, 0, -3.0]])
    normals = estimate_normals(points, cameras)
    cosine = np.einsum("ij,ij->i", normals, points)  # the true outward normal of a unit sphere
    assert np.percentile(cosine, 5) > 0.98


def test_poisson_surface_lies_on_the_sphere(tmp_path):
    rng = np.random.default_rng(2)
    points = rng.normal(size=(20000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    out = poisson_mesh(points, points.astype(np.float32), np.full((len(points), 3), 200, np.uint8),
                       tmp_path / "meshed-poisson.ply", MeshOptions(depth=7))
    vertices = read_ply_vertices(out)
    radius = np.linalg.norm(vertices, axis=1)
    assert len(vertices) > 1000
    # Most of the surface sits on the sphere; the extrapolated rest is what trimming is for.
    assert np.median(np.abs(radius - 1.0)) < 0.02
    assert not list(tmp_path.glob(".*part*"))
