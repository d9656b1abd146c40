"""The web variant of the model: ``model_web.glb``, with a face budget, smaller pages and
Draco-compressed geometry, for a viewer in a browser.

It is made from the saved ``model.blend`` (the trimmed, recoloured model), which is left
as it is: the faces are cut by Blender's Decimate modifier (collapse, applied by the
glTF exporter only), and the pages are JPEG copies at most ``page_size`` texels on a side
in a temporary folder the exporter reads and that goes afterwards.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..deps import cv2 as _cv2
from ..io.images import read_image, write_image
from ..options import option
from . import session
from .scene import export_glb
from .textures import reload_image, tile_path


@dataclass
class WebOptions:
    """What model_web.glb is made with; why these defaults: docs/decisions/web-model-budget.md."""

    max_faces: int = option(200_000, "face budget of the web model (Blender's Decimate modifier)", low=100,
                            metavar="N", flag="--web-faces")
    page_size: int = option(2048, "longest side of its texture pages", low=64, high=16384, unit="texels",
                            flag="--web-page-size")
    jpeg_quality: int = option(85, "its pages are JPEG at this quality (100 best)", low=1, high=100,
                               flag="--web-jpeg-quality")
    draco_level: int = option(6, "Draco compression level, 0 (fastest) .. 10 (smallest)", low=0, high=10,
                              flag="--web-draco-level")

class WebExportError(Exception):
    pass


def _triangles(objects) -> int:
    """Faces as a viewer draws them (and as the budget counts them): triangles."""
    count = 0
    for obj in objects:
        obj.data.calc_loop_triangles()
        count += len(obj.data.loop_triangles)
    return count


def run_web(blend: Path, destination: Path, options: WebOptions, progress) -> dict:
    """``destination`` (a .glb) from the textured meshes (uw_role='mesh') of ``blend``."""
    import bpy  # lazy: the core imports without Blender
    cv2 = _cv2()

    with session.blender_output_quieted():
        session.open_blend(str(blend))
        meshes = [obj for obj in bpy.data.objects if obj.type == "MESH" and obj.get("uw_role") == "mesh"]
        if not meshes:
            raise WebExportError(f"{blend}: no textured mesh (uw_role='mesh') to export")
        faces = _triangles(meshes)
        ratio = min(1.0, options.max_faces / max(faces, 1))
        for obj in meshes:
            if ratio < 1.0:
                modifier = obj.modifiers.new("uw web face budget", "DECIMATE")
                modifier.decimate_type = "COLLAPSE"
                modifier.ratio = ratio
        images = {node.image for obj in meshes for slot in obj.material_slots if slot.material
                  and slot.material.node_tree for node in slot.material.node_tree.nodes
                  if node.type == "TEX_IMAGE" and node.image is not None}
        count = sum(len(image.tiles) if image.source == "TILED" else 1 for image in images)
        progress.update(0.2, f"pages at most {options.page_size} texels, {count} of them")
        with tempfile.TemporaryDirectory(prefix=".uw_web_pages.", dir=destination.parent) as pages:
            sizes = []
            for index, image in enumerate(sorted(images, key=lambda i: i.name)):
                source = Path(bpy.path.abspath(image.filepath, library=image.library))
                folder = Path(pages) / str(index)  # one per image: two pages of one name do not meet
                folder.mkdir()
                numbers = [tile.number for tile in image.tiles] if image.source == "TILED" else [None]
                for number in numbers:  # a UDIM image: every tile's file (name.<UDIM>.png)
                    tile = Path(tile_path(str(source), number)) if number else source
                    pixels = read_image(tile)
                    height, width = pixels.shape[:2]
                    scale = min(1.0, options.page_size / max(height, width))
                    if scale < 1.0:
                        pixels = cv2.resize(pixels, (max(1, round(width * scale)), max(1, round(height * scale))),
                                            interpolation=cv2.INTER_AREA)
                    if pixels.dtype != np.uint8:  # 16-bit pages: JPEG holds 8 bits
                        pixels = (pixels / (np.iinfo(pixels.dtype).max / 255.0)).round().astype(np.uint8)
                    write_image(folder / f"{tile.stem}.jpg", pixels[..., :3] if pixels.ndim == 3 else pixels,
                                [cv2.IMWRITE_JPEG_QUALITY, options.jpeg_quality])
                    sizes.append(int(max(pixels.shape[:2])))
                image.filepath = str(folder / f"{source.stem}.jpg")
                reload_image(image)
            progress.update(0.5, f"exporting {destination.name} (Draco)")
            export_glb(meshes, destination, export_image_format="AUTO",
                       export_draco_mesh_compression_enable=True,
                       export_draco_mesh_compression_level=options.draco_level)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        web_faces = _triangles([obj.evaluated_get(depsgraph) for obj in meshes])
    progress.update(1.0, f"{destination.name}: {web_faces} faces, {destination.stat().st_size >> 10} KiB")
    return {"glb": str(destination), "faces_before": faces, "faces": web_faces, "pages": len(sizes),
            "page_size": max(sizes, default=0), "bytes": destination.stat().st_size}
