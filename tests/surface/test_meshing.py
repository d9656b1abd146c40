"""CPU meshing: oriented normals, and a Poisson surface on the true shape."""

from pathlib import Path

import numpy as np
import pytest

from uw_addon.surface.meshing import MeshOptions, estimate_normals, poisson_mesh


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


@pytest.mark.slow  # 3.5 s on a quiet machine, 12 to 57 s on a shared one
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


def test_texturing_cameras_project_like_colmap(tmp_path):
    """The surface stage's cameras (read with our numpy reader, rigs resolved) put every
    observed 3D point where COLMAP's own projection does, and meshing sees the same points."""
    import pycolmap

    from uw_addon.geometry.camera import cameras_from_model
    from uw_addon.io.colmap import read_model
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 2, 2, 3
    options.num_points3D = 200
    options.camera_model_id = pycolmap.CameraModelId.PINHOLE
    options.camera_params = [300.0, 310.0, 320.0, 240.0]
    options.camera_width, options.camera_height = 640, 480
    truth = pycolmap.synthesize_dataset(options)
    truth.write(str(tmp_path))
    for image in truth.images.values():
        (tmp_path / image.name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / image.name).write_bytes(b"")  # only has to exist
    model = read_model(tmp_path)
    cameras = {c.image_path.name: c for c in cameras_from_model(model, tmp_path)}
    assert len(cameras) == len(truth.images)
    xyz = np.array([p.xyz for p in truth.points3D.values()])
    for image in truth.images.values():
        camera = truth.cameras[image.camera_id]
        cam_points = np.array([image.cam_from_world() * p for p in xyz])
        front = cam_points[:, 2] > 0
        expected = np.array([camera.img_from_cam(p) for p in cam_points[front]])
        ours, depth = cameras[Path(image.name).name].project(xyz[front])
        np.testing.assert_allclose(ours, expected, atol=1e-6)  # both: the first pixel's corner at 0
        np.testing.assert_allclose(depth, cam_points[front, 2], rtol=1e-9)
    np.testing.assert_allclose(np.sort(model.points.xyz, axis=0), np.sort(xyz, axis=0), atol=1e-9)
