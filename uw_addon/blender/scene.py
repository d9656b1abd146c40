"""The pipeline's scene: the reconstruction and the textured mesh in a new .blend, recoloured, exported.

The same functions serve the CLI (:func:`run_blender` in a fresh file) and the Pipeline
operator (:func:`add_model`: the same files, and the model in the user's open scene).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..geometry.raster import udim_offset, udim_tile_at
from ..import_model.plan import ImportOptions, load
from ..io.files import atomic_path
from ..recolour.options import RecolourError
from . import import_scene, session
from .import_scene import use_camera
from .render import ReportRenders
from .session import removed_on_error
from .textures import base_colour_image_nodes, recolour_objects, tile_path

# What shade_photo_material makes of a photo texture: (value, label, description).
SHADING_CHOICES = (("principled", "Principled", "The photos as base colour, lit by the scene's lights, no shine"),
                   ("unlit", "Unlit", "The photos' own colours whatever the lights (KHR_materials_unlit in the "
                                      ".glb): what photogrammetry viewers show"))
SHADINGS = tuple(value for value, _, _ in SHADING_CHOICES)


class SceneError(Exception):
    """The model's scene cannot be built; the message names the file."""



def run_blender(workspace: Path, textured_obj: Path, out_dir: Path, options, progress, renders=None) -> dict:
    """A new .blend with the reconstruction and the textured mesh, recoloured; saved and exported.
    With ``renders`` (a folder): the report's stills there (:func:`build_scene`)."""
    with session.blender_output_quieted():
        session.new_blend()
        result = build_scene(workspace, textured_obj, options, progress.sub(0.0, 0.85), renders=renders)
        progress.update(0.85, "saving model.blend")
        result["blend"] = str(session.save_blend(out_dir / "model.blend"))
        if options.export_glb:
            progress.update(0.9, "exporting model.glb")
            result["glb"] = str(export_glb(result.pop("mesh_objects"), out_dir / "model.glb"))
    result.pop("mesh_objects", None)
    return result


def add_model(workspace: Path, textured_obj: Path, out_dir: Path, options, progress, scene, renders=None,
              save=True) -> dict:
    """What :func:`run_blender` writes (``model.blend``, ``model.glb``), from a session whose
    own file is open; the model's collection then joins ``scene``. ``save=False``: the model
    joins ``scene`` and no file is written.

    The model is built in a scene of its own, as :func:`run_blender` builds it in a new file
    (its camera and render size included); that scene alone is written as ``model.blend``
    (``bpy.data.libraries.write``: the open file is neither saved nor renamed, and none of
    its other data goes in); then the collection moves into ``scene`` (which gets the model's
    camera if it has none) and the scene of its own goes. Raises if the model could not be
    built (nothing is left of it); a file that could not be written is in the figures'
    ``"errors"`` as (file, exception), and the model stays in ``scene``.
    """
    import bpy  # lazy: the core imports without Blender
    own = bpy.data.scenes.new("uw model")
    errors = []
    try:
        result = build_scene(workspace, textured_obj, options, progress.sub(0.0, 0.85), own, renders)
        own.name = result["collection"]
        if save:
            progress.update(0.85, "saving model.blend")
            try:
                result["blend"] = str(save_scene_blend(own, out_dir / "model.blend"))
            except Exception as error:  # the model stands in the scene without it; say so
                errors.append((out_dir / "model.blend", error))
        scene.collection.children.link(bpy.data.collections[result["collection"]])
        if scene.camera is None and own.camera is not None:
            use_camera(own.camera, scene)
    finally:
        bpy.data.scenes.remove(own)
    mesh_objects = result.pop("mesh_objects")
    if save and options.export_glb:
        progress.update(0.9, "exporting model.glb")
        try:
            result["glb"] = str(export_glb(mesh_objects, out_dir / "model.glb"))
        except Exception as error:
            errors.append((out_dir / "model.glb", error))
    result["errors"] = errors
    return result


def save_scene_blend(scene, path: Path) -> Path:
    """``scene`` and the data it uses, alone, as the .blend ``path`` (atomically).

    Paths go in as "RELATIVE" remaps them (bpy 5.0.1, measured): a relative path is
    rebased onto the new file, an absolute one stays absolute, unless the open file was
    never saved, when all become relative to the new file. "RELATIVE_ALL" would leave a
    relative path relative to the open file, wrong from the new one. The file holds no UI
    data; opening it, Blender says "Library file, loading empty scene" and loads this scene."""
    import bpy  # lazy: the core imports without Blender
    path = Path(path).resolve()
    with atomic_path(path) as tmp:
        bpy.data.libraries.write(str(tmp), {scene}, path_remap="RELATIVE")
    return path


def build_scene(workspace: Path, textured_obj: Path, options, progress, scene=None, renders=None) -> dict:
    """Import the workspace's cameras and points and the textured mesh into ``scene``; recolour.

    With ``renders`` (a folder), the report's stills go there (:mod:`.render`), from between two
    photos: the untrimmed Poisson mesh (``workspace/meshed-poisson.ply``), the textured mesh before
    recolouring and after; the figures' ``renders`` name those made, a still that failed is a warning."""
    import bpy  # lazy: the core imports without Blender

    scene = scene or bpy.context.scene
    progress.update(0.05, "importing cameras and points")
    import_options = ImportOptions(path=str(workspace), import_meshes=False)
    plan = load(import_options, progress.sub(0.05, 0.3))
    with removed_on_error():  # a cancel included: nothing half-built stays in the user's file
        figures = import_scene.build(plan, import_options, scene)
        collection = bpy.data.collections[figures["collection"]]
        errors = []
        stills = _stills(scene, plan, renders, errors)
        try:
            if stills is not None:
                progress.update(0.33, "rendering the untrimmed mesh for the report")
                stills.render_mesh_file("render_untrimmed.png", Path(workspace) / "meshed-poisson.ply")
            result = _add_textured_mesh(textured_obj, collection, figures, options, progress, stills)
        finally:
            if stills is not None:
                stills.close()
        if renders is not None:
            result["renders"] = stills.made if stills is not None else {}
            result["warnings"] += [f"report: {error}" for error in errors + (stills.errors if stills else [])]
    progress.update(1.0, "scene built")
    return result


def _stills(scene, plan, folder, errors):
    """The report's renderer for this scene, or None (no folder asked for; too few cameras: in ``errors``)."""
    if folder is None:
        return None
    try:
        return ReportRenders(scene, [camera.camera for camera in plan.cameras], plan.extent, folder)
    except ValueError as error:
        errors.append(f"no stills of the model: {error}")
        return None


def _add_textured_mesh(textured_obj, collection, figures, options, progress, stills=None) -> dict:
    import bpy  # lazy: the core imports without Blender

    progress.update(0.35, "importing the textured mesh")
    before = set(bpy.data.objects)
    bpy.ops.wm.obj_import(filepath=str(textured_obj), forward_axis="Y", up_axis="Z")
    meshes = [obj for obj in bpy.data.objects if obj not in before and obj.type == "MESH"]
    for obj in meshes:
        obj["uw_role"] = "mesh"
        for parent in list(obj.users_collection):
            parent.objects.unlink(obj)
        collection.objects.link(obj)
    if not meshes:
        raise SceneError(f"{textured_obj}: Blender's OBJ importer made no mesh")
    for obj in meshes:
        join_pages(obj, textured_obj.stem)
    for material in {slot.material for obj in meshes for slot in obj.material_slots if slot.material}:
        shade_photo_material(material, options.shading)
    result = {"collection": collection.name, "cameras": figures.get("cameras"), "points": figures.get("points"),
              "mesh_faces": sum(len(obj.data.polygons) for obj in meshes), "mesh_objects": meshes,
              "warnings": []}
    if stills is not None:
        progress.update(0.45, "rendering the textured mesh for the report")
        stills.render("render_trimmed.png", meshes, "TEXTURE")

    if options.recolour:
        progress.update(0.5, "recolouring the textures together")
        try:
            recoloured, _ = recolour_objects(meshes, options.recolour_options,
                                              progress.sub(0.5, 1.0))
        except RecolourError as error:  # the model stands without it; say so
            result["warnings"].append(f"textures not recoloured: {error}")
        else:
            recolour_figures = recoloured.as_dict()
            result["recolour"] = {key: recolour_figures[key] for key in (
                "images", "cast_before", "cast_after", "shift", "residual_cast", "written", "backup", "backups")}
            result["warnings"] += [f"recolour: {warning}" for warning in recolour_figures["warnings"]]
            if stills is not None:
                progress.update(0.98, "rendering the recoloured mesh for the report")
                stills.render("render_recoloured.png", meshes, "TEXTURE")
    return result


_PAGE_FILE = re.compile(r"\.(1\d{3})\.[^.]+$")  # name.1001.png: a UDIM tile's file (page_file_name)


def _plain_data_slots(obj) -> bool:
    """Slots whose materials are the mesh's own, on a mesh of this object alone: what
    join_pages and split_pages change (an object-linked slot or a shared mesh is left alone)."""
    return obj.data.users == 1 and all(slot.link == "DATA" for slot in obj.material_slots)


def join_pages(obj, name: str):
    """The OBJ importer's one material per page as one material for all pages: its image is
    the pages as the tiles of one UDIM image (page k, from 1, on tile 1000 + k, labelled
    "page k"), and each face's UVs move onto its page's tile (u + 1 per page, a row up
    every ten). Returns the material, or None, with the object left as it is, when a slot's
    base colour is not one image file named as a page (``name.1001.png``), the pages are
    not one folder's tiles of one name, or one cannot be read.

    What it changes nothing of: Blender samples tile 1001 + k at u + k as it sampled page k
    at u (the tests render both); the recolouring reads and writes the same files; the .glb
    has a material per page again (:func:`export_glb`)."""
    import bpy  # lazy: the core imports without Blender
    mesh = obj.data
    if not obj.material_slots or mesh.uv_layers.active is None or not _plain_data_slots(obj):
        return None
    materials = [slot.material for slot in obj.material_slots]
    tiles, images, templates, image_nodes = [], [], set(), []
    for material in materials:
        nodes = base_colour_image_nodes(material)
        image_nodes.append(nodes[0][0] if len(nodes) == 1 and not nodes[0][1] else None)
        image = image_nodes[-1].image if image_nodes[-1] is not None else None
        if image is None or image.source != "FILE" or image.packed_file is not None:
            return None
        path = bpy.path.abspath(image.filepath, library=image.library)
        match = _PAGE_FILE.search(path)
        if match is None:
            return None
        tiles.append(int(match.group(1)))
        images.append(image)
        templates.add(path[:match.start(1)] + "<UDIM>" + path[match.end(1):])
    if len(set(tiles)) != len(tiles) or len(templates) != 1:
        return None
    first = int(np.argmin(tiles))
    try:
        tiled = bpy.data.images.load(bpy.path.abspath(images[first].filepath, library=images[first].library),
                                     check_existing=False)
    except RuntimeError:  # the first page cannot be read
        return None
    tiled.source = "TILED"  # Blender finds the folder's name.<UDIM>.png tiles and renames the path
    if not set(tiles) <= {tile.number for tile in tiled.tiles}:  # a page missing on disk
        bpy.data.images.remove(tiled)
        return None
    for tile in list(tiled.tiles):
        if tile.number not in tiles:  # another run's page left in the folder
            tiled.tiles.remove(tile)
    for tile in tiled.tiles:
        tile.label = f"page {tile.number - 1000}"
    tiled.name = Path(tiled.filepath).name
    tiled.colorspace_settings.name = images[first].colorspace_settings.name
    tiled.alpha_mode = images[first].alpha_mode

    slot = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("material_index", slot)
    corners = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("loop_total", corners)  # a face's corners follow the one before's
    column, row = udim_offset(tiles)
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    layer = mesh.uv_layers.active
    layer.uv.foreach_get("vector", uv)
    uv[0::2] += np.repeat(column.astype(np.float32)[slot], corners)
    uv[1::2] += np.repeat(row.astype(np.float32)[slot], corners)
    layer.uv.foreach_set("vector", uv)
    material = materials[first]
    image_nodes[first].image = tiled
    material.name = name
    mesh.materials.clear()
    mesh.materials.append(material)
    mesh.polygons.foreach_set("material_index", np.zeros(len(slot), np.int32))
    for unused in materials:
        if unused is not material and unused.users == 0:
            bpy.data.materials.remove(unused)
    for image in images:
        if image.users == 0:
            bpy.data.images.remove(image)
    return material


def split_pages(obj):
    """For the glTF exporter: an object whose one material colours with one UDIM image gets a
    material per tile (a copy of its own, named ``<material>.<tile>``, with the tile's file
    as a plain image) and each face's UVs back in 0..1. Returns what puts it all back (the
    UVs bit for bit: u + k - k is exact in float32 for k < 10), or None, with nothing
    changed, when ``obj`` is not such an object, a face lies on a tile the image has not, or
    a tile's file cannot be read.

    Why: Blender's exporter splits a tiled image into materials itself, in Python, face by
    face, far slower than with a material per page (docs/decisions/gltf-material-per-tile.md)."""
    import bpy  # lazy: the core imports without Blender
    mesh = obj.data
    if obj.type != "MESH" or len(obj.material_slots) != 1 or mesh.uv_layers.active is None or not mesh.polygons:
        return None
    if not _plain_data_slots(obj):
        return None
    material = obj.material_slots[0].material
    nodes = base_colour_image_nodes(material)
    if len(nodes) != 1 or nodes[0][1] or nodes[0][0].image is None or nodes[0][0].image.source != "TILED":
        return None  # (an image node inside a node group: the exporter's own split)
    node, image = nodes[0][0], nodes[0][0].image
    if image.packed_file is not None or len(image.packed_files):
        return None
    layer = mesh.uv_layers.active
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    layer.uv.foreach_get("vector", uv)
    corners = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("loop_total", corners)
    face_of_corner = np.repeat(np.arange(len(corners)), corners)
    face_uv = np.stack([np.bincount(face_of_corner, uv[0::2]), np.bincount(face_of_corner, uv[1::2])], 1)
    face_uv /= corners[:, None]
    face_tile = udim_tile_at(face_uv)
    column, row = udim_offset(face_tile)
    numbers = [tile.number for tile in image.tiles]
    if (face_uv < 0).any() or (face_uv[:, 0] >= 10).any() or not np.isin(face_tile, numbers).all():
        return None
    original_slots = np.empty(len(corners), np.int32)
    mesh.polygons.foreach_get("material_index", original_slots)
    template = bpy.path.abspath(image.filepath, library=image.library)
    made_materials, made_images = [], []
    try:
        for number in numbers:
            made_images.append(bpy.data.images.load(tile_path(template, number), check_existing=False))
    except RuntimeError:  # a tile's file that cannot be read: the exporter's own split says so
        for made in made_images:
            bpy.data.images.remove(made)
        return None

    def restore():
        layer.uv.foreach_set("vector", uv)
        mesh.materials.clear()
        mesh.materials.append(material)
        mesh.polygons.foreach_set("material_index", original_slots)
        for made in made_materials:
            bpy.data.materials.remove(made)
        for made in made_images:
            bpy.data.images.remove(made)

    try:
        mesh.materials.clear()
        slot_index = np.empty(len(corners), np.int32)
        for slot, (number, page) in enumerate(zip(numbers, made_images)):
            page.colorspace_settings.name = image.colorspace_settings.name
            page.alpha_mode = image.alpha_mode
            copy = material.copy()
            made_materials.append(copy)
            copy.name = f"{material.name}.{number}"
            next(n for n in copy.node_tree.nodes if n.name == node.name).image = page
            mesh.materials.append(copy)
            slot_index[face_tile == number] = slot
        mesh.polygons.foreach_set("material_index", slot_index)
        shifted = uv.copy()
        shifted[0::2] -= np.repeat(column, corners).astype(np.float32)
        shifted[1::2] -= np.repeat(row, corners).astype(np.float32)
        layer.uv.foreach_set("vector", shifted)
    except BaseException:  # half split: as it was, then the error
        restore()
        raise
    return restore


def shade_photo_material(material, shading: str = "principled") -> None:
    """A material whose colour is a photo texture, as an exhibition shows it.

    "principled": Principled BSDF with the page as base colour, fully rough, no specular
    highlight, not metallic (the photos already hold the light of the scene; a shine on them
    would be the lamp's, twice). "unlit": the page through a Background shader, which Blender's
    glTF exporter writes as KHR_materials_unlit (bpy 5.0.1, checked by the tests) and renders
    as the photo's own colours whatever the lights: what photogrammetry viewers show."""
    if shading not in SHADINGS:
        raise ValueError(f"shading {shading!r}: one of {', '.join(SHADINGS)}")
    tree = material.node_tree
    if tree is None:
        return
    output = tree.get_output_node("ALL")  # the one the recolouring's walk starts from too
    shader = next((n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"), None)
    if output is None or shader is None or not shader.inputs["Base Color"].is_linked:
        return  # not the OBJ importer's photo material: left as it is
    colour = shader.inputs["Base Color"].links[0].from_socket
    if shading == "principled":
        for name, value in (("Roughness", 1.0), ("Metallic", 0.0), ("Specular IOR Level", 0.0)):
            if name in shader.inputs and not shader.inputs[name].is_linked:
                shader.inputs[name].default_value = value
        return
    background = tree.nodes.new("ShaderNodeBackground")
    background.name = background.label = "Unlit photo"
    background.location = shader.location
    tree.links.new(colour, background.inputs["Color"])
    tree.links.new(background.outputs["Background"], output.inputs["Surface"])
    tree.nodes.remove(shader)


def export_glb(objects, destination: Path, **exporter_options) -> Path:
    """The given objects (with their textures) as one binary glTF, written atomically;
    ``exporter_options`` go to Blender's glTF exporter as they are (Draco, image format...).
    An object coloured by UDIM pages goes out with a material per page (:func:`split_pages`),
    and is as it was afterwards."""
    import bpy  # lazy: the core imports without Blender
    view_layer = bpy.context.view_layer
    selected, active = set(bpy.context.selected_objects), view_layer.objects.active
    restores = []
    try:
        for obj in view_layer.objects:
            obj.select_set(obj in objects)
        for obj in objects:  # each restore kept as soon as it exists: the finally puts back all made
            restore = split_pages(obj)
            if restore is not None:
                restores.append(restore)
        with atomic_path(destination) as tmp:
            bpy.ops.export_scene.gltf(filepath=str(tmp), export_format="GLB", use_selection=True,
                                      export_yup=True, export_apply=True, **exporter_options)
    finally:  # the user's selection and materials are theirs
        for restore in restores:
            restore()
        for obj in view_layer.objects:
            obj.select_set(obj in selected)
        view_layer.objects.active = active
    return destination
