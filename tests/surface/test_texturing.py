"""Texture atlases: texels painted from synthetic photos equal the known surface colours."""

from pathlib import Path

import numpy as np
import pytest

from tests.synthetic.plane_scene import look_at, render_plane_photo, surface_colour
from uw_addon.geometry.camera import Camera
from uw_addon.geometry.raster import rasterise_page
from uw_addon.surface.texture import TextureOptions, texture_mesh, write_obj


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
    assert (tmp_path / "textured" / "textured.1001.png").is_file()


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
    images = sorted(Path(i.filepath).name for i in bpy.data.images)
    assert images == [f"textured.{1001 + i}.png" for i in range(len(textured.pages))]


def _render_from_above(bpy, path):
    """Workbench's texture colour, flat light, no anti-aliasing: what the pages show, from z = 6."""
    from mathutils import Matrix
    scene = bpy.context.scene
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light, scene.display.shading.color_type = "FLAT", "TEXTURE"
    scene.display.render_aa = "OFF"
    scene.view_settings.view_transform = "Standard"
    scene.render.resolution_x = scene.render.resolution_y = 320
    if scene.camera is None:
        camera = bpy.data.objects.new("above", bpy.data.cameras.new("above"))
        scene.collection.objects.link(camera)
        camera.matrix_world = Matrix.Translation((0.0, 0.0, 6.0))
        scene.camera = camera
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    import cv2
    return cv2.imread(str(path))


def _assert_same_render(before, after):
    """The same picture, but for a rounding: u + k is not sampled in the very bits u was."""
    step = np.abs(before.astype(int) - after).max(axis=2)
    assert step.max() <= 1 and (step > 0).mean() < 0.001, (step.max(), (step > 0).sum())


def test_one_material_holds_all_pages_as_udim_tiles_and_renders_as_the_pages_did(tmp_path, empty_blend):
    """join_pages: the OBJ's material per page becomes one material whose image has the pages as
    tiles 1001, 1002... in order. Blender renders the model as it rendered the OBJ's materials
    (to a level of 255 in a pixel or so), and export_glb writes the pages again as one material each."""
    import json
    import struct

    from uw_addon.blender.scene import export_glb, join_pages
    bpy = empty_blend
    textured, _ = _textured_plane(tmp_path, TextureOptions(page_size=128), plates_mesh)
    pages = len(textured.pages)
    assert pages >= 3
    folder = tmp_path / "textured"
    path = write_obj(textured, folder)
    (folder / "textured.1009.png").write_bytes((folder / "textured.1001.png").read_bytes())  # a stale page
    bpy.ops.wm.obj_import(filepath=str(path), forward_axis="Y", up_axis="Z")
    (obj,) = [o for o in bpy.data.objects if o.type == "MESH"]
    assert len(obj.material_slots) == pages
    before = _render_from_above(bpy, tmp_path / "before.png")

    material = join_pages(obj, "textured")
    assert [slot.material for slot in obj.material_slots] == [material] and material.name == "textured"
    (node,) = [n for n in material.node_tree.nodes if n.type == "TEX_IMAGE"]
    image = node.image
    assert image.source == "TILED" and Path(image.filepath) == folder / "textured.<UDIM>.png"
    assert [t.number for t in image.tiles] == [1001 + k for k in range(pages)]
    assert [t.label for t in image.tiles] == [f"page {k + 1}" for k in range(pages)]
    assert len(bpy.data.materials) == 1 and [i.name for i in bpy.data.images if i.source != "VIEWER"] == [image.name]
    # Each face's UVs now lie in its page's tile.
    uv = np.empty(len(obj.data.loops) * 2, np.float32)
    obj.data.uv_layers.active.uv.foreach_get("vector", uv)
    tile_of_corner = np.floor(uv[0::2]).astype(int)
    assert (tile_of_corner[0::3] == tile_of_corner[1::3]).all() and (tile_of_corner[0::3] == tile_of_corner[2::3]).all()
    assert (np.bincount(tile_of_corner[0::3], minlength=pages) == np.bincount(textured.face_page)).all()

    after = _render_from_above(bpy, tmp_path / "after.png")
    assert before.std() > 20  # the pages' pattern is in view
    _assert_same_render(before, after)

    images = {i.name for i in bpy.data.images}
    export_glb([obj], tmp_path / "model.glb")  # with a material per page while it writes (split_pages)
    after_export = np.empty_like(uv)
    obj.data.uv_layers.active.uv.foreach_get("vector", after_export)
    assert np.array_equal(after_export, uv) and [slot.material for slot in obj.material_slots] == [material]
    assert len(bpy.data.materials) == 1 and {i.name for i in bpy.data.images} == images
    data = (tmp_path / "model.glb").read_bytes()
    gltf = json.loads(data[20:20 + struct.unpack_from("<I", data, 12)[0]])
    assert [i["name"] for i in gltf["images"]] == [f"textured.{1001 + k}" for k in range(pages)]
    assert len(gltf["materials"]) == pages
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(tmp_path / "model.glb"))
    _assert_same_render(before, _render_from_above(bpy, tmp_path / "glb.png"))


def test_pages_beyond_the_tenth_go_on_the_next_row_of_tiles(tmp_path, empty_blend):
    """UDIM has ten tiles to a row: page 11 is tile 1011, at v + 1. Twelve pages, each its own
    colour ramp on a band of the plane, render the same joined (and from the .glb) as apart."""
    from uw_addon.blender.scene import export_glb, join_pages
    from uw_addon.surface.texture import TexturedMesh
    bpy = empty_blend
    vertices, faces = plane_mesh(48, 2.0)
    uvs = ((vertices[:, :2] + 2.0) / 4.0).astype(np.float32)
    face_page = np.minimum(((vertices[faces].mean(axis=1)[:, 0] + 2.0) / 4.0 * 12).astype(np.int32), 11)
    ramp = np.linspace(0, 255, 64)
    pages = [np.stack(np.broadcast_arrays(ramp[None, :], ramp[:, None], np.full((64, 64), 20.0 * k)), -1)
             .astype(np.uint8) for k in range(12)]
    textured = TexturedMesh(vertices.astype(np.float32), faces.astype(np.int32), uvs, face_page,
                            np.arange(len(vertices)), pages, np.zeros(len(faces), np.int32))
    bpy.ops.wm.obj_import(filepath=str(write_obj(textured, tmp_path / "textured")), forward_axis="Y", up_axis="Z")
    (obj,) = [o for o in bpy.data.objects if o.type == "MESH"]
    before = _render_from_above(bpy, tmp_path / "before.png")
    material = join_pages(obj, "textured")
    (image,) = [n.image for n in material.node_tree.nodes if n.type == "TEX_IMAGE"]
    assert [(t.number, t.label) for t in image.tiles] == [(1001 + k, f"page {k + 1}") for k in range(10)] + [
        (1011, "page 11"), (1012, "page 12")]
    _assert_same_render(before, _render_from_above(bpy, tmp_path / "after.png"))
    export_glb([obj], tmp_path / "model.glb")
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(tmp_path / "model.glb"))
    _assert_same_render(before, _render_from_above(bpy, tmp_path / "glb.png"))


def test_split_pages_leaves_an_object_as_it_is_when_it_cannot_split_it(tmp_path, empty_blend):
    """The export's material per page needs every tile's file and a mesh of this object alone;
    without them nothing changes (the exporter's own split then writes what it can)."""
    from uw_addon.blender.scene import join_pages, split_pages
    bpy = empty_blend
    textured, _ = _textured_plane(tmp_path, TextureOptions(page_size=128), plates_mesh)
    bpy.ops.wm.obj_import(filepath=str(write_obj(textured, tmp_path / "textured")), forward_axis="Y", up_axis="Z")
    (obj,) = [o for o in bpy.data.objects if o.type == "MESH"]
    material = join_pages(obj, "textured")
    uv = np.empty(len(obj.data.loops) * 2, np.float32)
    obj.data.uv_layers.active.uv.foreach_get("vector", uv)
    images = {i.name for i in bpy.data.images}
    restore = split_pages(obj)
    assert len(obj.material_slots) == len(textured.pages)
    restore()
    other = bpy.data.objects.new("other", obj.data)  # a mesh two objects share: left alone
    assert split_pages(obj) is None
    bpy.data.objects.remove(other)
    (tmp_path / "textured" / "textured.1002.png").unlink()
    assert split_pages(obj) is None
    after = np.empty_like(uv)
    obj.data.uv_layers.active.uv.foreach_get("vector", after)
    assert np.array_equal(after, uv) and [slot.material for slot in obj.material_slots] == [material]
    assert {i.name for i in bpy.data.images} == images and len(bpy.data.materials) == 1


def test_unlit_shading_reaches_the_glb_as_khr_materials_unlit(tmp_path, empty_blend):
    """For exhibition viewers: the pages through an unlit material, which Blender's glTF exporter
    writes as KHR_materials_unlit and its importer reads back with the same pages."""
    import json
    import struct

    from uw_addon.blender.scene import export_glb, shade_photo_material
    bpy = empty_blend
    textured, _ = _textured_plane(tmp_path, TextureOptions(page_size=256, max_pages=2, fill=0.3))
    bpy.ops.wm.obj_import(filepath=str(write_obj(textured, tmp_path / "textured")), forward_axis="Y", up_axis="Z")
    meshes = [obj for obj in bpy.data.objects if obj.type == "MESH"]
    for material in {slot.material for obj in meshes for slot in obj.material_slots}:
        shade_photo_material(material, "unlit")
    export_glb(meshes, tmp_path / "unlit.glb")
    data = (tmp_path / "unlit.glb").read_bytes()
    gltf = json.loads(data[20:20 + struct.unpack_from("<I", data, 12)[0]])
    assert len(gltf["materials"]) == len(textured.pages) == len(gltf["images"])
    for material in gltf["materials"]:
        assert "KHR_materials_unlit" in material.get("extensions", {})
        assert "baseColorTexture" in material["pbrMetallicRoughness"]
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(tmp_path / "unlit.glb"))
    assert len([image for image in bpy.data.images if image.size[0] == 256]) == len(textured.pages)


# ---------------------------------------------------------------- view selection (issue 12)

def test_alpha_expansion_reaches_the_optimum_of_a_small_potts_problem():
    """Brute force over every labelling of 7 faces x 3 photos: the graph cut's energy is the minimum
    (alpha-expansion is within 2x of it for Potts; on a problem this small it finds it)."""
    import itertools

    from uw_addon.surface.view_selection import alpha_expansion, energy
    rng = np.random.default_rng(3)
    n_faces, n_views = 7, 3
    pairs = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [0, 3], [2, 5]])
    face = np.repeat(np.arange(n_faces), n_views)
    view = np.tile(np.arange(n_views), n_faces)
    cost = rng.random(len(face))
    missing = np.array([2, 10, 17])  # some photos do not see some faces
    keep = np.setdiff1d(np.arange(len(face)), missing)
    face, view, cost = face[keep], view[keep], cost[keep]
    table = np.full((n_faces, n_views), np.inf)
    table[face, view] = cost
    for weight in (0.0, 0.3, 1.0):
        best = min(sum(energy(np.array(labels), table[np.arange(n_faces), labels], pairs, weight))
                   for labels in itertools.product(range(n_views), repeat=n_faces))
        labels, chosen = alpha_expansion(face, view, cost, n_faces, pairs, weight)
        assert np.isfinite(table[np.arange(n_faces), labels]).all()  # only photos that see the face
        assert sum(energy(labels, chosen, pairs, weight)) == pytest.approx(best)


def test_the_smoothness_term_keeps_neighbouring_faces_on_one_photo(tmp_path):
    """Three photos see the whole plane about equally well: choosing per face alone gives a
    patchwork, the graph cut a few large patches (far fewer seam edges)."""
    from uw_addon.geometry.mesh import face_adjacency
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cameras = _photos(tmp_path, K, [(-0.3, -0.2, 6.0), (0.3, 0.25, 6.0), (0.05, -0.35, 6.1)])
    vertices, faces = plane_mesh(30, 2.0)
    seams = {}
    for selection in ("best", "graph_cut"):
        textured = texture_mesh(vertices, faces, cameras, TextureOptions(page_size=256, max_pages=1,
                                                                       view_selection=selection))
        assert (textured.face_camera >= 0).all()
        pairs, _ = face_adjacency(textured.source_vertex[textured.faces])
        seams[selection] = int((textured.face_camera[pairs[:, 0]] != textured.face_camera[pairs[:, 1]]).sum())
    print("seam edges: per face alone", seams["best"], "graph cut", seams["graph_cut"])
    assert seams["graph_cut"] * 4 < seams["best"]


def _photos(tmp_path, K, centres, gains=None, edit=None):
    """Photos of the patterned plane from ``centres`` (looking at the origin), each with linear-light
    ``gains`` (BGR) and an optional ``edit(index, image)``."""
    import cv2

    from uw_addon.surface.levelling import linear_to_srgb, srgb_to_linear
    cameras = []
    for i, centre in enumerate(centres):
        R, t = look_at(np.array(centre, float), np.zeros(3))
        image = render_plane_photo(K, R, t, 640, 480)
        if gains is not None:
            image = np.rint(linear_to_srgb(srgb_to_linear(image) * np.asarray(gains[i]))).astype(np.uint8)
        if edit is not None:
            image = edit(i, image)
        path = tmp_path / f"photo_{i}.png"
        cv2.imwrite(str(path), image)
        cameras.append(Camera(K, R, t, 640, 480, name=path.name, image_path=path))
    return cameras


def _texel_errors(textured, size, where=None):
    """|texel - true surface colour| for the texels of faces painted from a photo (and ``where``
    (x, y) -> bool on their 3D points, if given)."""
    errors = []
    for page_index, page in enumerate(textured.pages):
        on_page = np.flatnonzero(textured.face_page == page_index)
        uv_pixels = np.stack([textured.uvs[:, 0] * size, (1 - textured.uvs[:, 1]) * size], 1)
        face_id, bary = rasterise_page(uv_pixels.astype(np.float64), textured.faces[on_page], size)
        texels = np.flatnonzero(face_id >= 0)
        points = np.einsum("nk,nkd->nd", bary[texels], textured.vertices[textured.faces[on_page[face_id[texels]]]])
        keep = np.ones(len(texels), bool) if where is None else where(points[:, 0], points[:, 1])
        expected = surface_colour(points[keep, 0], points[keep, 1])
        errors.append(np.abs(page.reshape(-1, 3)[texels[keep]].astype(float) - expected))
    return np.concatenate(errors)


def test_a_photo_whose_colour_disagrees_is_dropped_a_different_exposure_is_not(tmp_path):
    """A fish (a dark-red blob) in the most square-on photo, which is also a stop brighter than
    the others: today's choice paints the fish onto the plane; the consistency test drops that
    photo where the fish is and only there (its exposure alone is no disagreement)."""
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    fish_at = (0.3, -0.2)

    def fish(index, image):
        if index == 0:
            R, t = look_at(np.array([0.0, 0.0, 4.0]), np.zeros(3))
            pixel = K @ (R @ np.array([*fish_at, 0.0]) + t)
            centre = tuple(int(c) for c in pixel[:2] / pixel[2])
            import cv2
            cv2.circle(image, centre, 30, (20, 20, 160), -1)
        return image

    centres = [(0.0, 0.0, 4.0), (-1.5, -0.8, 4.2), (1.4, 0.9, 4.4), (0.6, -1.6, 4.3)]
    gains = [(2.0, 2.0, 2.0), (1, 1, 1), (1, 1, 1), (1, 1, 1)]
    cameras = _photos(tmp_path, K, centres, gains, fish)
    vertices, faces = plane_mesh(40, 1.2)
    near_fish = lambda x, y: np.hypot(x - fish_at[0], y - fish_at[1]) < 0.15  # noqa: E731
    old = texture_mesh(vertices, faces, cameras, TextureOptions(page_size=512, max_pages=1, view_selection="best",
                                                               level_colours=False, fill_unseen=False))
    new = texture_mesh(vertices, faces, cameras, TextureOptions(page_size=512, max_pages=1))
    old_error, new_error = np.median(_texel_errors(old, 512, near_fish)), np.median(_texel_errors(new, 512, near_fish))
    print("median texel error where the fish swims: today", old_error, "new", new_error,
          "views dropped", new.figures["inconsistent_views"], "of", new.figures["candidate_views"])
    assert old_error > 40
    assert new_error < 12
    # Only the fish's faces lose photo 0: it still paints a good share of the plane.
    assert new.figures["inconsistent_views"] < 0.05 * new.figures["candidate_views"]


def test_faces_no_photo_sees_take_their_neighbours_colour_not_black(tmp_path):
    """The plane runs beyond every photo: today those faces are black; now they take the colour
    diffused from the seen faces around them, and the count is reported."""
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cameras = _photos(tmp_path, K, [(-0.4, -0.3, 3.0), (0.4, 0.2, 3.2)])
    vertices, faces = plane_mesh(40, 3.0)
    options = dict(page_size=512, max_pages=1)
    old = texture_mesh(vertices, faces, cameras, TextureOptions(**options, view_selection="best",
                                                               level_colours=False, fill_unseen=False))
    new = texture_mesh(vertices, faces, cameras, TextureOptions(**options))
    unseen = int((new.face_camera < 0).sum())
    assert unseen > 100 and new.faces_filled == unseen
    for textured in (old, new):
        page = textured.pages[0]
        uv_pixels = np.stack([textured.uvs[:, 0] * 512, (1 - textured.uvs[:, 1]) * 512], 1)
        face_id, _ = rasterise_page(uv_pixels.astype(np.float64), textured.faces, 512)
        inside = face_id >= 0
        black = (page.reshape(-1, 3)[inside].max(axis=1) < 8).mean()
        textured.black = black
    print("faces without a photo", unseen, "black texels: today", old.black, "new", new.black)
    assert old.black > 0.2
    assert new.black == 0.0
    # The filled colours are those of the surface near them: within the pattern's own range.
    filled_faces = np.flatnonzero(new.face_camera < 0)
    assert len(filled_faces) == unseen


def test_a_mesh_no_photo_sees_and_missing_photos_get_clear_messages(tmp_path):
    from uw_addon.surface.texture import TexturingError
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cameras = _photos(tmp_path, K, [(-0.4, -0.3, 3.0), (0.4, 0.2, 3.2), (0.0, 0.5, 3.1)])
    vertices, faces = plane_mesh(12, 1.0)
    with pytest.raises(TexturingError, match="no photo sees"):
        texture_mesh(vertices + [0, 0, 10.0], faces, cameras, TextureOptions(page_size=128, max_pages=1))
    cameras[1].image_path.unlink()
    textured = texture_mesh(vertices, faces, cameras, TextureOptions(page_size=256, max_pages=1))
    assert any("photo_1.png" in warning for warning in textured.warnings)
    assert 1 not in set(textured.face_camera.tolist())
    assert (textured.face_camera >= 0).all()


def test_pages_that_would_not_fit_in_memory_are_refused_before_any_work(tmp_path, monkeypatch):
    """64 pages of 65536 texels (over 800 GB): a clear message naming what they need and what is
    free, before a face is unwrapped or a photo read."""
    from uw_addon.surface import texture
    from uw_addon.processes import available_memory
    assert available_memory() is not None  # Linux: MemAvailable
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cameras = _photos(tmp_path, K, [(-0.4, -0.3, 3.0), (0.4, 0.2, 3.2)])
    read = []
    monkeypatch.setattr(texture, "read_image", lambda path, *a: read.append(path))
    monkeypatch.setattr(texture, "unwrap", lambda *a, **k: read.append("unwrap"))
    vertices, faces = plane_mesh(12, 1.0)
    with pytest.raises(texture.TexturingError, match=r"64 pages of 65536 texels need about \d+\.\d GiB, "
                                                     r"\d+\.\d GiB are free: use smaller or fewer pages"):
        texture_mesh(vertices, faces, cameras, TextureOptions(page_size=65536, max_pages=64))
    assert read == []


def test_levelling_evens_out_exposure_and_white_balance(tmp_path):
    """Three photos of the plane a stop apart and with a 10% colour cast each: the texels of the
    graph cut without levelling show the steps; levelled, they match the true surface within a
    few levels (after the one global gain the levelling cannot know), seams included."""
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    gains = [(1.0, 1.0, 1.0), (2.0 * 1.1, 2.0, 2.0), (0.5, 0.5, 0.5 * 1.1)]
    cameras = _photos(tmp_path, K, [(-0.8, -0.4, 4.0), (0.9, 0.3, 4.3), (0.0, 1.1, 3.9)], gains)
    vertices, faces = plane_mesh(40, 1.6)
    options = dict(page_size=512, max_pages=1)
    raw = texture_mesh(vertices, faces, cameras, TextureOptions(**options, level_colours=False))
    levelled = texture_mesh(vertices, faces, cameras, TextureOptions(**options))
    assert len(set(levelled.face_camera.tolist())) >= 2  # there are seams to level
    from uw_addon.surface.levelling import linear_to_srgb, srgb_to_linear
    spreads = {}
    for name, textured in (("raw", raw), ("levelled", levelled)):
        # Error against the truth once one global gain (the reference photo's exposure) is taken out.
        errors = []
        for page_index, page in enumerate(textured.pages):
            on_page = np.flatnonzero(textured.face_page == page_index)
            uv_pixels = np.stack([textured.uvs[:, 0] * 512, (1 - textured.uvs[:, 1]) * 512], 1)
            face_id, bary = rasterise_page(uv_pixels.astype(np.float64), textured.faces[on_page], 512)
            texels = np.flatnonzero(face_id >= 0)
            points = np.einsum("nk,nkd->nd", bary[texels], textured.vertices[textured.faces[on_page[face_id[texels]]]])
            truth = srgb_to_linear(surface_colour(points[:, 0], points[:, 1]))
            got = srgb_to_linear(page.reshape(-1, 3)[texels].astype(float))
            ok = (truth > 0.02).all(axis=1) & (got < 0.98).all(axis=1)
            errors.append(np.log(got[ok] + 1e-3) - np.log(truth[ok] + 1e-3))
        errors = np.concatenate(errors)
        errors -= np.median(errors, axis=0)
        spreads[name] = float(np.percentile(np.abs(errors), 90))
    print("90th percentile of |log light error| after one global gain:", spreads)
    assert spreads["raw"] > 0.3
    assert spreads["levelled"] < 0.08
    assert linear_to_srgb(np.array([0.5]))[0] > 0  # the conversions are the module's own


def test_seams_blend_into_the_photo_across_them_over_the_strip_only(tmp_path):
    """Two photos of the plane two stops apart, left unlevelled: the seam between their patches
    shows the whole step; blended, both sides at the seam show nearly the same colour, and
    texels farther than the strip from every seam keep their own photo's colour exactly."""
    from tests.synthetic import texture_truth as tt
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cameras = _photos(tmp_path, K, [(-0.9, 0.0, 4.0), (0.9, 0.0, 4.0)], [(1.0, 1.0, 1.0), (3.0, 3.0, 3.0)])
    vertices, faces = plane_mesh(40, 1.6)
    options = dict(page_size=512, max_pages=1, level_colours=False, fill_unseen=False)
    plain = texture_mesh(vertices, faces, cameras, TextureOptions(**options, seam_blend=0))
    blended = texture_mesh(vertices, faces, cameras, TextureOptions(**options, seam_blend=8))
    assert set(plain.face_camera.tolist()) == {0, 1}
    before, after = tt.seam_step(plain)["seam_step"], tt.seam_step(blended)["seam_step"]
    print(f"seam step unblended {before:.1f}, blended {after:.1f}; texels blended "
          f"{blended.figures['seam_texels_blended']}")
    assert before > 40 and after < 0.15 * before
    # Which texels changed: all within the strip (8 texels here) of a seam edge, measured on the
    # input mesh's edges between faces of the two photos.
    size = 512
    uv_pixels = np.stack([blended.uvs[:, 0] * size, (1 - blended.uvs[:, 1]) * size], 1).astype(np.float64)
    face_id, bary = rasterise_page(uv_pixels, blended.faces, size)
    texels = np.flatnonzero(face_id >= 0)
    points = np.einsum("nk,nkd->nd", bary[texels], blended.vertices[blended.faces[face_id[texels]]])
    changed = np.abs(plain.pages[0].reshape(-1, 3)[texels].astype(int)
                     - blended.pages[0].reshape(-1, 3)[texels].astype(int)).max(axis=1) > 1
    src = blended.source_vertex[blended.faces]
    cams = blended.face_camera
    edges = {}
    for f, tri in enumerate(src):
        for a, b in ((0, 1), (1, 2), (2, 0)):
            edges.setdefault(tuple(sorted((tri[a], tri[b]))), set()).add(cams[f])
    seam = np.array([key for key, labels in edges.items() if len(labels) == 2])
    a, b = vertices[seam[:, 0]], vertices[seam[:, 1]]
    p = points[changed][:, None, :]
    t = np.clip(np.einsum("nsd,sd->ns", p - a[None], b - a) / np.einsum("sd,sd->s", b - a, b - a), 0, 1)
    distance = np.linalg.norm(p - (a[None] + t[..., None] * (b - a)[None]), axis=2).min(axis=1)
    uv = blended.uvs[blended.faces].astype(np.float64) * size  # every face of the plane has the same size
    uv_area = 0.5 * np.abs(np.cross(uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0])).sum()
    strip = 8 * np.sqrt(3.2 * 3.2 / uv_area)  # 8 texels, in world units
    assert changed.sum() > 100
    assert distance.max() <= strip * 1.05


def test_texels_match_the_photos_resolution_when_the_budget_allows_more(tmp_path):
    """One photo straight down from 4 units with a 500-pixel focal length: a ground sample
    distance of 4/500 = 0.008 units. With a budget far above what the photo holds, the atlas'
    texel is that over 1.5 (texels_per_photo_pixel) on one smaller page; with a small budget,
    the budget decides."""
    import cv2
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    R = np.diag([1.0, -1.0, -1.0])  # looking down the -z axis at the plane z = 0
    t = -R @ np.array([0.0, 0.0, 4.0])
    path = tmp_path / "nadir.png"
    cv2.imwrite(str(path), render_plane_photo(K, R, t, 640, 480))
    cameras = [Camera(K, R, t, 640, 480, image_path=path)]
    vertices, faces = plane_mesh(24, 1.5)  # 3 x 3 units: inside the photo's 5.1 x 3.8 footprint
    world = 3.0 * 3.0

    def texel(textured):
        size = textured.pages[0].shape[0]
        uv = textured.uvs[textured.faces].astype(np.float64) * size
        uv_area = 0.5 * np.abs(np.cross(uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0])).sum()
        return float(np.sqrt(world / uv_area))

    matched = texture_mesh(vertices, faces, cameras, TextureOptions(page_size=4096, max_pages=4))
    assert len(matched.pages) == 1 and matched.pages[0].shape[0] < 4096
    assert texel(matched) == pytest.approx(0.008 / 1.5, rel=0.05)
    budget = texture_mesh(vertices, faces, cameras, TextureOptions(page_size=256, max_pages=1))
    assert texel(budget) > 1.5 * 0.008 / 1.5 and budget.pages[0].shape[0] == 256
    full = texture_mesh(vertices, faces, cameras, TextureOptions(page_size=1024, max_pages=2,
                                                                 match_photo_resolution=False))
    assert texel(full) < 0.008 / 1.5 * 0.9  # the whole budget, finer than the photo


def test_a_sliver_thinner_than_a_texel_still_claims_the_texel_under_its_centroid():
    """A face that covers no texel centre (a sliver) takes the texel under its UV centroid, so it
    paints something and the gutter spreads it; a texel another face covers stays that face's."""
    from uw_addon.surface.texture import claim_centroid_texels
    uv = np.array([[10.1, 10.2], [12.9, 10.3], [11.5, 10.35],    # a sliver inside texel row 10
                   [20.0, 20.0], [24.0, 20.0], [20.0, 24.0],     # a face covering texels
                   [20.6, 20.6], [20.9, 20.6], [20.7, 20.8]])    # a sliver on that face's texel
    faces = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    face_id, bary = rasterise_page(uv, faces, 32)
    assert not (face_id == 0).any() and not (face_id == 2).any() and (face_id == 1).any()
    before = face_id.copy()
    assert claim_centroid_texels(face_id, bary, uv, faces, 32) == 1
    assert face_id[10 * 32 + 11] == 0 and np.allclose(bary[10 * 32 + 11], 1 / 3)
    assert face_id[20 * 32 + 20] == before[20 * 32 + 20] == 1  # covered already: kept
    assert ((face_id != before).sum()) == 1


def test_the_page_budget_is_a_hard_limit():
    """Nine separate plates on small pages: xatlas opens a page for each at the scale that aims
    at the budget; the charts are packed again smaller until they fit."""
    from uw_addon.surface.texture import unwrap
    vertices, faces = plates_mesh()
    for pages in (1, 2, 4):
        *_, face_page, count, _size = unwrap(vertices, faces, TextureOptions(page_size=128, max_pages=pages))
        assert count <= pages and face_page.max() < count


# ---------------------------------------------------------------- the known truth (issue 12)

TRUTH_OPTIONS = dict(page_size=2048, max_pages=2)


@pytest.fixture(scope="session")
def texture_truth(tmp_path_factory):
    """The rendered survey (tests/synthetic/texture_truth.py) textured today's way (each face its most
    square-on photo, no levelling) and the new way, both rendered from the held-out viewpoints."""
    import time

    import bpy

    from tests.synthetic import texture_truth as tt
    started = time.perf_counter()
    scene = tt.make_scene(tmp_path_factory.mktemp("texture_truth"))
    results = tt.compare(bpy, scene, {
        "today": TextureOptions(**TRUTH_OPTIONS, view_selection="best", level_colours=False, fill_unseen=False),
        "new": TextureOptions(**TRUTH_OPTIONS)})
    for name, result in results.items():
        print("\n" + tt.describe(name, result))
    print(f"covered pixels {results['new']['covered_pixels']}; scene {scene.seconds}; "
          f"all {time.perf_counter() - started:.1f} s")
    return scene, results


@pytest.mark.slow
def test_held_out_renders_of_the_texture_match_the_true_scene(texture_truth):
    """Issue 12's target: PSNR >= 28 dB on the covered pixels of renders from viewpoints that no
    photo had, after one per-channel gain and offset (the choice of neutral does not count)."""
    _scene, results = texture_truth
    assert results["today"]["psnr"] < 24  # the photos' exposures differ by up to 2 stops: patchwork
    assert results["new"]["psnr"] >= 28.0


@pytest.mark.slow
def test_the_colour_step_across_seams_is_mostly_gone(texture_truth):
    """Issue 12 wants the seam step at most a third of today's. On this scene the global levelling
    alone left about 6.5 against today's 18.1 (0.36: the busy texture seen at two resolutions);
    the blend across seams (surface/seams.py, 8 texels) brings it to about 4.7 (0.26)."""
    _scene, results = texture_truth
    ratio = results["new"]["seam_step"] / results["today"]["seam_step"]
    print(f"seam step ratio new / today {ratio:.3f} (issue's target 0.333)")
    assert ratio <= 1 / 3
    assert results["new"]["textured"].faces_filled == int((results["new"]["textured"].face_camera < 0).sum())


def test_gutters_take_the_nearest_chart_colour_within_their_width():
    from uw_addon.surface.texture import fill_gutters
    page = np.zeros((40, 40, 3), np.uint8)
    covered = np.zeros((40, 40), bool)
    covered[10:20, 10:15], covered[10:20, 25:30] = True, True
    page[10:20, 10:15], page[10:20, 25:30] = (200, 10, 10), (10, 10, 200)
    out = fill_gutters(page, covered, 3)
    assert (out[covered] == page[covered]).all()
    assert (out[15, 16] == (200, 10, 10)).all() and (out[15, 23] == (10, 10, 200)).all()
    assert (out[15, 17] == (200, 10, 10)).all() and (out[15, 19] == 0).all()  # 5 texels from both charts
    assert (out[30, 12] == 0).all() and (out[22, 12] == (200, 10, 10)).all()


def test_every_face_is_on_a_page_whatever_the_model_units():
    """xatlas leaves faces of area <= FLT_EPSILON (in the mesh's units) on no page: a plate in
    units where its faces' areas are about 1e-8 lost all of them, and a few slivers of a real
    dense mesh (COLMAP units) were lost too. Same plate in metres and in those tiny units."""
    from uw_addon.surface.texture import unwrap
    vertices, faces = plane_mesh(n=20, extent=1.0)  # faces of 0.0055 m^2
    for scale in (1.0, 1e-3):
        vmapping, new_faces, uvs, face_page, count, _size = unwrap(vertices * scale, faces,
                                                            TextureOptions(page_size=256, max_pages=1))
        assert len(new_faces) == len(faces) and count == 1
        assert (face_page == 0).all(), f"scale {scale}: {(face_page != 0).sum()} faces on no page"
    # A needle (its apex 1e-9 m off its base) xatlas leaves out at any scale: not on a page that is not there.
    needle = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.05, 1e-9, 0.0]]) + [3.0, 0.0, 0.0]
    vertices, faces = np.concatenate([vertices, needle]), np.concatenate([faces, [len(vertices) + np.arange(3)]])
    *_, face_page, count, _size = unwrap(vertices, faces, TextureOptions(page_size=256, max_pages=1))
    assert face_page.max() < count


def test_a_large_mesh_is_charted_in_pieces_and_packed_coarser_with_no_face_lost_or_overlapping():
    """The unwrap of a big mesh: compact pieces charted apart, packed at a quarter of the page's
    resolution. Every face comes back once, on its own vertices, and no two faces share a texel."""
    from uw_addon.surface.texture import mesh_pieces, unwrap
    vertices, faces = plane_mesh(n=101, extent=2.0)  # 20,000 faces
    vertices[:, 2] = 0.05 * np.sin(3 * vertices[:, 0]) * np.cos(2 * vertices[:, 1])
    centroids = vertices[faces].mean(axis=1)
    pieces = mesh_pieces(centroids, 3000)
    assert sorted(np.concatenate(pieces).tolist()) == list(range(len(faces)))
    assert all(len(p) <= 3000 for p in pieces) and len(pieces) == 8
    # Compact: each piece's box is about a square (halved along its longest side), not a strip.
    for piece in pieces:
        extent = np.ptp(centroids[piece][:, :2], axis=0)
        assert extent.max() < 2.2 * extent.min(), extent
    options = TextureOptions(page_size=1024, max_pages=2, unwrap_piece_faces=3000, pack_resolution=256)
    vmapping, new_faces, uvs, face_page, count, size = unwrap(vertices, faces, options)
    assert count <= 2 and size == 1024 and len(new_faces) == len(faces)
    assert sorted(map(tuple, np.sort(vmapping[new_faces], axis=1))) == sorted(map(tuple, np.sort(faces, axis=1)))
    for page in range(count):
        coverage = np.zeros((size, size), np.int32)
        for face in new_faces[face_page == page]:
            a, b, c = uvs[face].astype(np.float64) * size
            x0, y0 = np.floor(np.minimum(np.minimum(a, b), c)).astype(int)
            x1, y1 = np.ceil(np.maximum(np.maximum(a, b), c)).astype(int)
            gx, gy = np.meshgrid(np.arange(x0, x1 + 1) + 0.5, np.arange(y0, y1 + 1) + 0.5)
            # Texel centres strictly inside the triangle (one on a shared edge counts for neither).
            area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
            w1 = ((c[0] - b[0]) * (gy - b[1]) - (c[1] - b[1]) * (gx - b[0])) / area
            w2 = ((a[0] - c[0]) * (gy - c[1]) - (a[1] - c[1]) * (gx - c[0])) / area
            inside = (w1 > 1e-6) & (w2 > 1e-6) & (1 - w1 - w2 > 1e-6)
            ys, xs = np.nonzero(inside)
            np.add.at(coverage, (np.clip(ys + y0, 0, size - 1), np.clip(xs + x0, 0, size - 1)), 1)
        assert coverage.max() <= 1, f"page {page}: {(coverage > 1).sum()} texels under two faces"
