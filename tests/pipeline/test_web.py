"""The web variant of the model: a face budget, smaller pages, Draco, read back by Blender."""

import json
import struct

import numpy as np

from uw_addon.blender.web import WebOptions, run_web
from uw_addon.progress import Progress


def glb_json(path):
    data = path.read_bytes()
    length, kind = struct.unpack_from("<I4s", data, 12)
    assert data[:4] == b"glTF" and kind == b"JSON"
    return json.loads(data[20:20 + length])


def textured_model(bpy, folder, page=1024):
    """A saved .blend with a textured mesh of about 20k faces, its page a file beside it."""
    import cv2
    texture = folder / "textured_page.png"
    rng = np.random.default_rng(0)
    cv2.imwrite(str(texture), rng.integers(0, 255, (page, page, 3), dtype=np.uint8))
    bpy.ops.mesh.primitive_uv_sphere_add(segments=128, radius=1.0, ring_count=80)
    obj = bpy.context.active_object
    obj["uw_role"] = "mesh"
    material = bpy.data.materials.new("page")
    if material.node_tree is None:  # Blender 4.x; from 5.0 on materials always have nodes
        material.use_nodes = True
    node = material.node_tree.nodes.new("ShaderNodeTexImage")
    node.image = bpy.data.images.load(str(texture))
    shader = material.node_tree.nodes["Principled BSDF"]
    material.node_tree.links.new(node.outputs["Color"], shader.inputs["Base Color"])
    obj.data.materials.append(material)
    bpy.ops.wm.save_as_mainfile(filepath=str(folder / "model.blend"))
    obj.data.calc_loop_triangles()
    return len(obj.data.loop_triangles), texture.read_bytes()


def test_web_glb_keeps_the_budget_smaller_pages_and_draco(empty_blend, tmp_path):
    bpy = empty_blend
    faces, page_bytes = textured_model(bpy, tmp_path)
    assert faces > 18000
    blend_bytes = (tmp_path / "model.blend").read_bytes()
    figures = run_web(tmp_path / "model.blend", tmp_path / "model_web.glb",
                             WebOptions(max_faces=3000, page_size=256), Progress())
    assert figures["faces_before"] == faces and figures["faces"] <= 3000 * 1.05 and figures["page_size"] == 256
    gltf = glb_json(tmp_path / "model_web.glb")
    assert "KHR_draco_mesh_compression" in gltf["extensionsRequired"]
    assert [image["mimeType"] for image in gltf["images"]] == ["image/jpeg"]
    # The model and its page are as they were; no temporary folder is left.
    assert (tmp_path / "model.blend").read_bytes() == blend_bytes
    assert (tmp_path / "textured_page.png").read_bytes() == page_bytes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.blend", "model_web.glb", "textured_page.png"]
    # Blender's own importer reads it back: the budgeted triangles, a 256-texel page.
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(tmp_path / "model_web.glb"))
    meshes = [obj for obj in bpy.data.objects if obj.type == "MESH"]
    triangles = 0
    for obj in meshes:
        obj.data.calc_loop_triangles()
        triangles += len(obj.data.loop_triangles)
    assert 0 < triangles <= 3000 * 1.05
    assert [tuple(image.size) for image in bpy.data.images] == [(256, 256)]


def test_web_glb_of_a_udim_model_has_every_tile_as_a_page(empty_blend, tmp_path):
    """The pipeline's model keeps its pages as the tiles of one image (name.<UDIM>.png): the web
    copy makes a JPEG of every tile, and the exporter writes each as a page of its own."""
    import cv2
    bpy = empty_blend
    rng = np.random.default_rng(1)
    for number in (1001, 1002):
        cv2.imwrite(str(tmp_path / f"page.{number}.png"), rng.integers(0, 255, (512, 512, 3), dtype=np.uint8))
    bpy.ops.mesh.primitive_uv_sphere_add(segments=64, radius=1.0, ring_count=40)
    obj = bpy.context.active_object
    obj["uw_role"] = "mesh"
    uv = np.empty(len(obj.data.loops) * 2, np.float32)
    obj.data.uv_layers.active.uv.foreach_get("vector", uv)
    uv[0:len(uv) // 2:2] += 1.0  # the first half of the corners on tile 1002
    obj.data.uv_layers.active.uv.foreach_set("vector", uv)
    material = bpy.data.materials.new("pages")
    node = material.node_tree.nodes.new("ShaderNodeTexImage")
    node.image = bpy.data.images.load(str(tmp_path / "page.1001.png"))
    node.image.source = "TILED"
    assert [tile.number for tile in node.image.tiles] == [1001, 1002]
    shader = material.node_tree.nodes["Principled BSDF"]
    material.node_tree.links.new(node.outputs["Color"], shader.inputs["Base Color"])
    obj.data.materials.append(material)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "model.blend"))
    before = sorted(p.name for p in tmp_path.iterdir())

    figures = run_web(tmp_path / "model.blend", tmp_path / "model_web.glb",
                             WebOptions(max_faces=3000, page_size=256), Progress())
    assert figures["pages"] == 2 and figures["page_size"] == 256
    gltf = glb_json(tmp_path / "model_web.glb")
    assert [(image["name"], image["mimeType"]) for image in gltf["images"]] == [
        ("page.1001", "image/jpeg"), ("page.1002", "image/jpeg")]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before + ["model_web.glb"])
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(tmp_path / "model_web.glb"))
    assert sorted(tuple(image.size) for image in bpy.data.images) == [(256, 256), (256, 256)]
