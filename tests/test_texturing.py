"""Texture atlases: texels painted from synthetic photos equal the known surface colours."""

import numpy as np

from uw_addon.geometry.camera import Camera
from uw_addon.geometry.raster import rasterise_page
from uw_addon.surface.texture import TextureOptions, texture_mesh, write_obj


def surface_colour(x, y):
    """The ground truth: a smooth colour pattern on the plane z = 0 (BGR, 0..255)."""
    return np.stack([128 + 90 * np.sin(2.1 * x), 128 + 90 * np.cos(1.7 * y),
                     128 + 60 * np.sin(1.3 * (x + y))], axis=-1)


def render_plane_photo(camera_K, R, t, width, height):
    """What a pinhole camera sees of the plane: back-project each pixel centre to z = 0."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays_cam = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], axis=-1) @ np.linalg.inv(camera_K).T
    rays = rays_cam @ R  # to world (R is cam_from_world)
    centre = -R.T @ t
    s = -centre[2] / rays[..., 2]
    points = centre + rays * s[..., None]
    return np.clip(np.rint(surface_colour(points[..., 0], points[..., 1])), 0, 255).astype(np.uint8)


def look_at(centre, target):
    forward = target - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])  # rows: camera x (right), y (down), z (forward)
    return R, -R @ centre


def plane_mesh(n=24, extent=2.0):
    xs = np.linspace(-extent, extent, n)
    gx, gy = np.meshgrid(xs, xs)
    vertices = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return vertices, faces


def test_texels_match_the_surface_seen_by_the_photos(tmp_path):
    import cv2
    width, height = 640, 480
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cameras = []
    for i, centre in enumerate([(-1.0, -0.5, 4.0), (1.2, 0.4, 4.5), (0.0, 1.5, 3.8)]):
        R, t = look_at(np.array(centre), np.zeros(3))
        path = tmp_path / f"photo_{i}.png"
        cv2.imwrite(str(path), render_plane_photo(K, R, t, width, height))
        cameras.append(Camera(K, R, t, width, height, image_path=path))
    vertices, faces = plane_mesh()
    textured = texture_mesh(vertices, faces, cameras, TextureOptions(page_size=512, max_pages=1))
    assert len(textured.pages) >= 1
    assert (textured.face_camera >= 0).mean() > 0.9

    # Independent check: for texels inside faces, the colour must be the pattern at
    # that texel's 3D point (computed here from UVs and barycentrics, not by the code).
    errors = []
    size = 512
    for page_index, page in enumerate(textured.pages):
        on_page = np.flatnonzero(textured.face_page == page_index)
        uv_pixels = np.stack([textured.uvs[:, 0] * size, (1 - textured.uvs[:, 1]) * size], 1)
        face_id, bary = rasterise_page(uv_pixels.astype(np.float64), textured.faces[on_page], size)
        texels = np.flatnonzero(face_id >= 0)
        f = on_page[face_id[texels]]
        keep = textured.face_camera[f] >= 0
        texels, f = texels[keep], f[keep]
        points = np.einsum("nk,nkd->nd", bary[texels], textured.vertices[textured.faces[f]])
        expected = surface_colour(points[:, 0], points[:, 1])
        errors.append(np.abs(page.reshape(-1, 3)[texels].astype(float) - expected))
    errors = np.concatenate(errors)
    assert np.median(errors) < 3.0, np.median(errors)
    assert np.percentile(errors, 95) < 12.0

    obj = write_obj(textured, tmp_path / "textured")
    text = obj.read_text()
    assert text.count("\nf ") == len(textured.faces)
    assert (tmp_path / "textured" / "textured_0.png").is_file()


def test_hidden_faces_are_not_painted_from_a_camera_that_cannot_see_them(tmp_path):
    """A small plate floating above the plane hides part of it from a camera overhead."""
    import cv2

    from uw_addon.surface.texture import choose_cameras
    K = np.array([[400.0, 0, 200], [0, 400.0, 200], [0, 0, 1]])
    R, t = look_at(np.array([0.0, 0.0, 5.0]), np.zeros(3))
    path = tmp_path / "overhead.png"
    cv2.imwrite(str(path), np.zeros((400, 400, 3), np.uint8))
    camera = Camera(K, R, t, 400, 400, image_path=path)
    ground, ground_faces = plane_mesh(30, 2.0)
    plate, plate_faces = plane_mesh(6, 0.5)
    plate[:, 2] = 1.0
    vertices = np.concatenate([ground, plate])
    faces = np.concatenate([ground_faces, plate_faces + len(ground)])
    from uw_addon.geometry.mesh import face_geometry
    centres = face_geometry(vertices, faces).centroids
    chosen = choose_cameras(vertices, faces, [camera], TextureOptions())
    # Ground faces right under the plate's centre are hidden; faces far from it are seen.
    under = (np.abs(centres[:, 0]) < 0.25) & (np.abs(centres[:, 1]) < 0.25) & (centres[:, 2] == 0)
    far = (np.abs(centres[:, 0]) > 1.2) & (centres[:, 2] == 0)
    assert under.any() and far.any()
    assert (chosen[under] == -1).all()
    assert (chosen[far] == 0).mean() > 0.9


def plates_mesh():
    """Nine separate plates on the plane: nine charts, so small pages overflow onto several."""
    vertices, faces = [], []
    for ox in (-1.2, 0.0, 1.2):
        for oy in (-1.2, 0.0, 1.2):
            v, f = plane_mesh(8, 0.5)
            faces.append(f + sum(len(p) for p in vertices))
            vertices.append(v + [ox, oy, 0.0])
    return np.concatenate(vertices), np.concatenate(faces)


def _textured_plane(tmp_path, options, mesh=plane_mesh):
    import cv2
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cameras = []
    for i, centre in enumerate([(-1.0, -0.5, 4.0), (1.2, 0.4, 4.5), (0.0, 1.5, 3.8)]):
        R, t = look_at(np.array(centre), np.zeros(3))
        path = tmp_path / f"photo_{i}.png"
        cv2.imwrite(str(path), render_plane_photo(K, R, t, 640, 480))
        cameras.append(Camera(K, R, t, 640, 480, image_path=path))
    vertices, faces = mesh()
    return texture_mesh(vertices, faces, cameras, options), cameras


def test_each_photo_is_decoded_once_across_pages_when_the_cache_holds_them(tmp_path, monkeypatch):
    from uw_addon.surface import texture
    decoded = []
    real_read = texture.read_image
    monkeypatch.setattr(texture, "read_image", lambda path, *a: decoded.append(path) or real_read(path, *a))
    textured, cameras = _textured_plane(tmp_path, TextureOptions(page_size=128), plates_mesh)
    assert len(textured.pages) >= 2
    assert len(decoded) == len(set(decoded))  # none twice
    decoded.clear()
    _textured_plane(tmp_path, TextureOptions(page_size=128, photo_cache_bytes=0), plates_mesh)
    assert len(decoded) > len(set(decoded))  # without a cache, pages share photos: decoded again


def test_obj_reads_back_in_blenders_importer(tmp_path, empty_blend):
    """Blender's own OBJ reader (independent of our writer) sees our vertices, UVs and pages."""
    bpy = empty_blend
    textured, _ = _textured_plane(tmp_path, TextureOptions(page_size=256, max_pages=2, fill=0.3))
    path = write_obj(textured, tmp_path / "textured")
    bpy.ops.wm.obj_import(filepath=str(path), forward_axis="Y", up_axis="Z")
    meshes = [obj.data for obj in bpy.data.objects if obj.type == "MESH"]
    assert sum(len(m.polygons) for m in meshes) == len(textured.faces)
    for mesh in meshes:
        corners = np.empty(len(mesh.loops), np.int64)
        mesh.loops.foreach_get("vertex_index", corners)
        positions = np.empty(len(mesh.vertices) * 3, np.float32)
        mesh.vertices.foreach_get("co", positions)
        uv = np.empty(len(mesh.loops) * 2, np.float32)
        mesh.uv_layers.active.data.foreach_get("uv", uv)
        loop_positions = positions.reshape(-1, 3)[corners]
        # every loop's (position, uv) pair is one of ours
        ours = {tuple(np.round(np.r_[v, t], 4)) for v, t in zip(textured.vertices, textured.uvs)}
        theirs = {tuple(np.round(np.r_[v, t], 4)) for v, t in zip(loop_positions, uv.reshape(-1, 2))}
        assert theirs <= ours
    assert {m.name.rsplit(".", 1)[0] for m in bpy.data.materials} >= {f"textured_{i}" for i in range(len(textured.pages))}
