"""The scene side of recolouring: which images colour the selected objects, and their UVs.

Only images that reach a shader's base colour count (Image Texture "Color"
outputs feeding Principled "Base Color", or the "Color" of Diffuse/Emission,
through colour mixing, reroutes and node groups); normal, roughness and other
data maps are never touched. ``bpy`` is imported inside the functions.

File-backed images are read and written with OpenCV by the core (``image.pixels``
costs 3.4 s and 1 GiB per 8K image); packed images travel as their file bytes,
with the original kept as a fake-user copy in the .blend.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry.raster import coverage_mask, udim_offset
from ..recolour.backup import default_backup_dir, restore
from ..recolour.engine import recolour
from ..recolour.options import MANIFEST, RecolourError, RecolourOptions, TexturePage
from ..recolour.pages import check_page

COLOUR_SHADERS = {"BSDF_DIFFUSE", "EMISSION", "BSDF_TRANSLUCENT", "SUBSURFACE_SCATTERING", "BACKGROUND"}
FORMAT_SUFFIX = {"PNG": ".png", "JPEG": ".jpg", "TIFF": ".tif", "OPEN_EXR": ".exr", "OPEN_EXR_MULTILAYER": ".exr",
                 "TARGA": ".tga", "BMP": ".bmp", "HDR": ".hdr", "WEBP": ".webp"}
BACKUP_SUFFIX = ".uw_backup"
WRITTEN_KEY = "uw_recolour_written"  # sha1 of the packed bytes we wrote (a second run keeps the first backup)


# ---------------------------------------------------------------- node trees

def _links_into(socket):
    return [link for link in socket.links if link.is_valid and not link.is_muted]


def _by_identifier(sockets, identifier):
    return next((s for s in sockets if s.identifier == identifier), None)


def _walk_input(socket, groups, found, mode):
    for link in _links_into(socket):
        _walk_output(link.from_node, link.from_socket, groups, found, mode)


def _walk_output(node, output, groups, found, mode):
    """Collect (image node, group path) feeding ``output``; mode "shader" or "colour"."""
    if node.mute:
        for internal in node.internal_links:
            if internal.to_socket == output:
                _walk_input(internal.from_socket, groups, found, mode)
        return
    kind = node.type
    if kind == "TEX_IMAGE":
        if output.identifier == "Color" and node.image is not None:
            found.append((node, groups))
    elif kind == "REROUTE":
        _walk_input(node.inputs[0], groups, found, mode)
    elif kind == "GROUP":
        if node.node_tree is None:
            return
        for inner in node.node_tree.nodes:
            if inner.type == "GROUP_OUTPUT" and inner.is_active_output:
                socket = _by_identifier(inner.inputs, output.identifier)
                if socket is not None:
                    _walk_input(socket, groups + (node,), found, mode)
    elif kind == "GROUP_INPUT":
        if groups:  # back out to the group node's input in the outer tree
            socket = _by_identifier(groups[-1].inputs, output.identifier)
            if socket is not None:
                _walk_input(socket, groups[:-1], found, mode)
    elif mode == "shader":
        colour = node.inputs.get("Base Color")
        if colour is None and kind in COLOUR_SHADERS:
            colour = node.inputs.get("Color")
        if colour is not None:
            _walk_input(colour, groups, found, "colour")
        for socket in node.inputs:
            if socket.type == "SHADER":
                _walk_input(socket, groups, found, "shader")
    else:  # colour maths (mix, hue/saturation, ...): only colour inputs; a factor is data
        for socket in node.inputs:
            if socket.type == "RGBA" and socket.enabled:
                _walk_input(socket, groups, found, "colour")


def base_colour_image_nodes(material) -> list:
    """Image Texture nodes whose colour reaches the material's surface colour: [(node, group path)]."""
    tree = material.node_tree if material is not None else None
    if tree is None:
        return []
    output = tree.get_output_node("ALL")
    if output is None:
        return []
    found = []
    _walk_input(output.inputs["Surface"], (), found, "shader")
    seen, unique = set(), []
    for node, groups in found:
        if node.as_pointer() not in seen:
            seen.add(node.as_pointer())
            unique.append((node, groups))
    return unique


def _uv_map_of(node):
    """The UV map name an Image Texture node samples ("" = the render UV map; None = not a plain UV map)."""
    links = _links_into(node.inputs["Vector"])
    if not links:
        return ""
    source = links[0].from_node
    if source.type == "UVMAP":
        return source.uv_map
    if source.type == "TEX_COORD" and links[0].from_socket.identifier == "UV":
        return ""
    return None


# ---------------------------------------------------------------- meshes

def _uv_triangles(mesh, uv_name: str, material_indices) -> np.ndarray:
    """(T, 3, 2) UVs of the triangles of ``mesh`` whose material slot is in ``material_indices``."""
    if not mesh.uv_layers:
        return np.empty((0, 3, 2), np.float32)
    layer = mesh.uv_layers.get(uv_name) if uv_name else None
    if layer is None:
        layer = next((l for l in mesh.uv_layers if l.active_render), mesh.uv_layers[0])
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    layer.uv.foreach_get("vector", uv)
    mesh.calc_loop_triangles()
    count = len(mesh.loop_triangles)
    loops = np.empty(count * 3, np.int32)
    mesh.loop_triangles.foreach_get("loops", loops)
    slots = np.empty(count, np.int32)
    mesh.loop_triangles.foreach_get("material_index", slots)
    keep = np.isin(slots, list(material_indices))
    return uv.reshape(-1, 2)[loops.reshape(-1, 3)[keep]]


def _images_of_object(obj):
    """{image: [(material slot index, uv map name or None)]} and the problems found."""
    problems = []
    uses = {}
    slots = [slot.material for slot in obj.material_slots]
    if not any(slots):
        problems.append(f"{obj.name}: has no material")
        return uses, problems
    for index, material in enumerate(slots):
        if material is None:
            continue
        nodes = base_colour_image_nodes(material)
        if not nodes:
            problems.append(f"{obj.name}: material '{material.name}' has no image texture on its base colour")
        for node, _groups in nodes:
            uses.setdefault(node.image, []).append((index, _uv_map_of(node)))
    return uses, problems


# ---------------------------------------------------------------- images

def _is_linear(image) -> bool:
    name = image.colorspace_settings.name.lower()
    return "linear" in name or "non-color" in name or "aces" in name or name in ("raw", "xyz")


def tile_path(template: str, number: int) -> str:
    u, v = udim_offset(number)
    return template.replace("<UDIM>", str(number)).replace("<UVTILE>", f"u{u + 1}_v{v + 1}")


def reload_image(image) -> None:
    """``image.reload()``, a UDIM image's tiles kept as they were. Blender's reload looks for the
    tiles on disk again (bpy 5.0.1, measured): a tile that was removed comes back if its file is
    there, and every tile's label but the first's goes."""
    if image.source != "TILED":
        image.reload()
        return
    labels = {tile.number: tile.label for tile in image.tiles}
    image.reload()
    for tile in list(image.tiles):
        if tile.number not in labels:
            image.tiles.remove(tile)
    for tile in image.tiles:
        tile.label = labels[tile.number]


def _file_suffix(image) -> str:
    suffix = Path(image.filepath).suffix.lower()
    return suffix or FORMAT_SUFFIX.get(image.file_format, ".png")


@dataclass
class Gathered:
    """What the selected objects' materials colour with, ready for :func:`recolour`."""
    pages: list = field(default_factory=list)            # TexturePage
    targets: dict = field(default_factory=dict)          # id(page) -> (image, tile number or None)
    warnings: list = field(default_factory=list)
    skipped: list = field(default_factory=list)          # (name, reason)
    objects: list = field(default_factory=list)


def gather(objects, options: RecolourOptions | None = None) -> Gathered:
    """Pages (with UV coverage) for every base-colour image of ``objects`` (mesh objects)."""
    import bpy  # lazy: the core imports without Blender
    options = options or RecolourOptions()
    out = Gathered(objects=[o.name for o in objects])
    triangles = {}   # image -> list of (T,3,2) arrays
    unknown_uv = set()
    for obj in objects:
        if obj.type != "MESH":
            out.warnings.append(f"{obj.name}: not a mesh, ignored")
            continue
        uses, problems = _images_of_object(obj)
        out.warnings.extend(problems)
        for image, slot_uvs in uses.items():
            for slot, uv_name in slot_uvs:
                if uv_name is None:
                    unknown_uv.add(image)
                    continue
                triangles.setdefault(image, []).append(_uv_triangles(obj.data, uv_name, [slot]))
            triangles.setdefault(image, [])

    chosen = {o.as_pointer() for o in objects}
    for other in bpy.data.objects:
        if other.type != "MESH" or other.as_pointer() in chosen:
            continue
        shared = [img.name for img in _images_of_object(other)[0] if img in triangles]
        for name in shared:
            out.warnings.append(f"texture '{name}' is also used by '{other.name}' (not selected): "
                                f"it changes there too")

    for image, parts in triangles.items():
        uv = np.concatenate(parts) if parts else np.empty((0, 3, 2), np.float32)
        if image in unknown_uv:
            out.warnings.append(f"{image.name}: sampled through a mapping node; all its texels count")
            uv = None
        _add_pages(out, image, uv, options)
    return out


def _cover(uv, erode_px, tile=None):
    if uv is None:
        return None
    return lambda height, width: coverage_mask(uv, width, height, erode_px, tile)


def _add_pages(out: Gathered, image, uv, options: RecolourOptions):
    import bpy  # lazy: the core imports without Blender
    linear = _is_linear(image)
    name = image.name
    if image.source == "TILED":
        if image.packed_file is not None or len(image.packed_files):
            out.skipped.append((name, "packed UDIM images are not supported: unpack them first"))
            return
        template = bpy.path.abspath(image.filepath, library=image.library)
        tiles = [(tile.number, TexturePage(Path(tile_path(template, tile.number)).name,
                                           path=Path(tile_path(template, tile.number)),
                                           coverage=_cover(uv, options.erode_px, tile.number), linear=linear))
                 for tile in image.tiles]
        # Its tiles are one texture: recoloured together or not at all (one tile alone would leave a seam,
        # and a later run with the tile back would measure a half-neutral cast).
        refused = [(number, reason) for number, page in tiles if (reason := check_page(page))]
        if refused:
            number, reason = refused[0]
            out.skipped.append((name, f"tile {number}: {reason}; none of its {len(tiles)} tiles is recoloured"))
            return
        for number, page in tiles:
            out.pages.append(page)
            out.targets[id(page)] = (image, number)
        return
    if image.source != "FILE":
        out.skipped.append((name, f"a {image.source.lower()} image, not a file: save or pack it first"))
        return
    if image.packed_file is not None:
        page = TexturePage(name, data=bytes(image.packed_file.data), suffix=_file_suffix(image),
                           coverage=_cover(uv, options.erode_px), linear=linear)
    else:
        path = Path(bpy.path.abspath(image.filepath, library=image.library))
        page = TexturePage(name, path=path, coverage=_cover(uv, options.erode_px), linear=linear)
    out.pages.append(page)
    out.targets[id(page)] = (image, None)


# ---------------------------------------------------------------- packed backups and applying results

def _backup_name(image) -> str:
    return image.name + BACKUP_SUFFIX


def _back_up_packed(image, original: bytes) -> None:
    """Keep a packed image's original bytes as a fake-user copy (kept when the .blend is saved)."""
    import bpy  # lazy: the core imports without Blender
    backup = bpy.data.images.get(_backup_name(image))
    ours = image.get(WRITTEN_KEY) == hashlib.sha1(original).hexdigest()
    if backup is not None and ours:
        return  # a second run: the backup holds the true original
    if backup is not None:
        bpy.data.images.remove(backup)
    backup = image.copy()
    backup.name = _backup_name(image)
    backup.use_fake_user = True


def _repack(image, data: bytes) -> None:
    # reload() would re-pack from the file path on disk: replace the packed bytes instead.
    image.unpack(method="REMOVE")
    image.pack(data=data, data_len=len(data))


def apply_results(gathered: Gathered, result) -> None:
    """Main thread: packed images take their new bytes (after their backup); file images are reloaded,
    those an interrupted run had changed and this one put back included."""
    import bpy  # lazy: the core imports without Blender
    written = set(result.written)
    reloaded = set()
    undone = {Path(p) for p in result.undone}
    for image in bpy.data.images if undone else ():
        if image.packed_file is not None or image.source not in ("FILE", "TILED"):
            continue
        path = Path(bpy.path.abspath(image.filepath, library=image.library)).resolve()
        if path in undone or (image.source == "TILED" and path.parent in {u.parent for u in undone}):
            reload_image(image)
            reloaded.add(image.as_pointer())
    for page in gathered.pages:
        if page.name not in written:
            continue
        image, _ = gathered.targets[id(page)]
        if page.new_data is not None:  # a packed page (one page per image) that was recoloured
            # Here, not before the run: a run that writes nothing (already neutral) makes no copy in the .blend.
            _back_up_packed(image, page.data)
            _repack(image, page.new_data)
            image[WRITTEN_KEY] = hashlib.sha1(page.new_data).hexdigest()
        elif image.as_pointer() not in reloaded:
            reload_image(image)
            reloaded.add(image.as_pointer())


def recolour_objects(objects, options: RecolourOptions | None = None, progress=None):
    """Gather, back up, recolour and apply, synchronously: the CLI, background operators and tests.

    Returns (RecolourResult, Gathered); ``result.warnings`` includes the scene's warnings.
    """
    options = options or RecolourOptions()
    gathered = gather(objects, options)
    if not gathered.pages:
        raise RecolourError("no texture images to recolour: " + ("; ".join(
            gathered.warnings + [f"{n}: {r}" for n, r in gathered.skipped]) or "nothing selected"))
    result = run_core(gathered, options, progress)
    apply_results(gathered, result)
    return result, gathered


def run_core(gathered: Gathered, options: RecolourOptions, progress=None):
    """The part that may run in a worker thread: no bpy here."""
    try:
        result = recolour(gathered.pages, options, progress)
    except RecolourError as error:
        details = gathered.warnings + [f"{n}: {r}" for n, r in gathered.skipped]
        raise RecolourError("; ".join([str(error)] + details)) from None
    result.warnings[:0] = gathered.warnings
    result.skipped[:0] = gathered.skipped
    return result


def restore_objects(objects, progress=None, backup_dir=None) -> dict:
    """Bring back the originals of the objects' textures: files from their backup folders, packed
    images from their copies in the .blend. Returns restored/unchanged/failed/undone lists."""
    import bpy  # lazy: the core imports without Blender
    gathered = gather(objects)
    summary = {"restored": [], "unchanged": [], "failed": [], "backup": [], "warnings": [], "undone": []}
    folders = [Path(backup_dir)] if backup_dir else []
    for page in gathered.pages if not backup_dir else ():
        if page.path is not None:
            folder = default_backup_dir(page.path)
            if folder not in folders:
                folders.append(folder)
    for folder in folders:
        if not (folder / MANIFEST).is_file():
            continue
        done = restore(folder, progress, only=[p.path for p in gathered.pages if p.path is not None])
        for key in ("restored", "unchanged", "failed", "warnings", "undone"):
            summary[key] += done[key]
        summary["backup"].append(str(folder))
    reloaded = set()
    for page in gathered.pages:
        image, _ = gathered.targets[id(page)]
        if page.data is not None:
            backup = bpy.data.images.get(_backup_name(image))
            if backup is None or backup.packed_file is None:
                continue
            original = bytes(backup.packed_file.data)
            if original == page.data:
                summary["unchanged"].append(image.name)
            else:
                _repack(image, original)
                summary["restored"].append(image.name)
            if WRITTEN_KEY in image:
                del image[WRITTEN_KEY]
        elif image.as_pointer() not in reloaded:
            reload_image(image)
            reloaded.add(image.as_pointer())
    if not summary["backup"] and not summary["restored"] and not summary["unchanged"]:
        raise RecolourError("no recolour backup found for these objects' textures")
    return summary

