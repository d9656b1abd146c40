"""The geometry core against brute force: the UV rasteriser, the z-buffer, face geometry, the
camera (its projection against COLMAP's own is checked in test_meshing.py)."""

import numpy as np

from uw_addon.geometry.camera import Camera, intrinsics
from uw_addon.geometry.mesh import compact, face_geometry
from uw_addon.geometry.raster import coverage_mask, nearest_depth_grid, rasterise_page


def _centres_in_triangles(corners, size):
    """Per texel (row-major), which triangles contain its centre (same-side test of the three
    edges, the triangle's own orientation), in plain numpy over every texel and triangle."""
    jj, ii = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    p = np.stack([jj.ravel(), ii.ravel()], axis=1)[:, None, :]           # (texels, 1, 2)
    a, b, c = corners[None, :, 0], corners[None, :, 1], corners[None, :, 2]

    def cross(o, q, r):
        return (q[..., 0] - o[..., 0]) * (r[..., 1] - o[..., 1]) - (q[..., 1] - o[..., 1]) * (r[..., 0] - o[..., 0])
    d1, d2, d3 = cross(a, b, p), cross(b, c, p), cross(c, a, p)
    return ((d1 >= 0) & (d2 >= 0) & (d3 >= 0)) | ((d1 <= 0) & (d2 <= 0) & (d3 <= 0))


def test_rasterise_page_equals_brute_force_and_its_barycentrics_give_the_centres():
    rng = np.random.default_rng(4)
    size = 48
    uv_pixels = rng.uniform(-5, size + 5, (90, 2))
    faces = rng.integers(0, len(uv_pixels), (40, 3))
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    face_id, bary = rasterise_page(uv_pixels, faces, size)
    inside = _centres_in_triangles(uv_pixels[faces], size)
    # The later face wins where faces overlap; texels exactly on an edge may go either way.
    expected = np.where(inside.any(axis=1), inside.shape[1] - 1 - np.argmax(inside[:, ::-1], axis=1), -1)
    agree = face_id == expected
    assert agree.mean() > 0.995 and (expected >= 0).sum() > 300
    covered = np.flatnonzero(face_id >= 0)
    centres = np.stack([covered % size + 0.5, covered // size + 0.5], axis=1)
    rebuilt = np.einsum("nk,nkd->nd", bary[covered].astype(np.float64), uv_pixels[faces[face_id[covered]]])
    np.testing.assert_allclose(rebuilt, centres, atol=1e-3)
    assert (bary[covered] > -1e-3).all()


def test_coverage_and_page_rasteriser_cover_the_same_texels():
    """One rasteriser: the page painter and the coverage mask (Blender's UVs, V up) agree."""
    rng = np.random.default_rng(8)
    size = 64
    uvs = rng.uniform(0, 1, (60, 2))
    faces = rng.integers(0, len(uvs), (30, 3))
    uv_pixels = np.stack([uvs[:, 0] * size, (1 - uvs[:, 1]) * size], axis=1)
    face_id, _ = rasterise_page(uv_pixels, faces, size)
    mask = coverage_mask(uvs[faces], size, size, erode_px=0)
    assert np.array_equal(face_id.reshape(size, size) >= 0, mask)


def test_nearest_depth_grid_is_the_minimum_per_cell():
    rng = np.random.default_rng(2)
    pixels = rng.uniform(-10, 110, (5000, 2))
    depth = rng.uniform(-1, 5, 5000)
    grid = nearest_depth_grid(pixels, depth, 10, 8, 10.0)
    expected = np.full((8, 10), np.inf)
    for (u, v), z in zip(pixels, depth):
        gx, gy = int(np.floor(u / 10)), int(np.floor(v / 10))
        if z > 0 and 0 <= gx < 10 and 0 <= gy < 8:
            expected[gy, gx] = min(expected[gy, gx], z)
    np.testing.assert_array_equal(grid, expected)


def test_face_geometry_of_a_known_triangle_and_compact():
    vertices = np.array([[0, 0, 0], [3, 0, 0], [0, 4, 0], [9, 9, 9]], float)
    geometry = face_geometry(vertices, np.array([[0, 1, 2]]))
    np.testing.assert_allclose(geometry.centroids, [[1, 4 / 3, 0]])
    np.testing.assert_allclose(geometry.normals, [[0, 0, 1]])
    np.testing.assert_allclose(geometry.areas, [6.0])
    np.testing.assert_allclose(geometry.longest_edges, [5.0])
    kept, faces = compact(vertices, np.array([[2, 1, 0]]))
    assert len(kept) == 3 and (kept[faces[0]] == vertices[[2, 1, 0]]).all()


def test_camera_centre_projection_and_image_bounds():
    # Looking straight down from 2 m above the origin: +x right, +y down in the image.
    R = np.diag([1.0, -1.0, -1.0])
    camera = Camera(intrinsics(500, 500, 320, 240), R, -R @ np.array([0, 0, 2.0]), 640, 480)
    np.testing.assert_allclose(camera.centre, [0, 0, 2])
    pixels, depth = camera.project(np.array([[0, 0, 0], [0.4, 0.2, 0], [0, 0, 3]]))
    np.testing.assert_allclose(pixels[:2], [[320, 240], [420, 190]])
    np.testing.assert_allclose(depth, [2, 2, -1])
    assert camera.inside(pixels, depth).tolist() == [True, True, False]
    assert camera.inside(np.array([[639.9, 479.9], [640.0, 0.0]]), np.ones(2)).tolist() == [True, False]
