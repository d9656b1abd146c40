"""The whole chain, headless: photos in, ``model.blend`` and ``model.glb`` out.

    out/enhanced/         enhanced photos (same names, EXIF kept)
    out/workspace/        a standard COLMAP workspace (database, sparse/0, dense/,
                          meshed-poisson.ply, textured/ mesh and atlas pages)
    out/model.blend       cameras, point cloud and the trimmed, recoloured textured mesh
    out/model.glb         the textured mesh for the exhibition
    out/summary.json      every stage's figures

Each step calls the same core function as its own CLI stage and operator. The
mesh is trimmed before it is textured (no atlas space for the cocoon); the
recolouring works on the textured mesh's pages after import, in place (they are
this run's own files, and a backup is kept all the same).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from .fileio import atomic_write_text
from .progress import null_progress

# The sample that ships with the repository (not with the extension zip).
SAMPLE_IMAGES = Path(__file__).resolve().parent.parent / "samples" / "pool" / "images"


class PipelineError(Exception):
    pass


@dataclasses.dataclass
class PipelineOptions:
    enhance: bool = True
    trim: bool = True
    recolour: bool = True
    mesh_depth: int = 9
    page_size: int = 4096
    max_pages: int = 4
    enhance_options: object = None      # enhance.EnhanceOptions (defaults when None)
    reconstruct_options: object = None  # reconstruct.ReconstructOptions
    export_glb: bool = True
    blender: bool = True  # False: stop after the textured mesh (a child process without bpy)


# Share of the progress bar each step takes (measured on the sample, roughly).
_STEPS = (("enhance", 0.05), ("reconstruct", 0.55), ("surface", 0.25), ("blender", 0.15))


def run_pipeline(images, out_dir, options: PipelineOptions | None = None, progress=None) -> dict:
    """Run every stage on ``images`` (a folder or files) into ``out_dir``; return the figures."""
    from .enhance import EnhanceOptions, enhance_batch
    from .reconstruct import ReconstructOptions, reconstruct
    from .surface import SurfaceOptions, build_surface
    from .meshing import MeshOptions
    from .texturing import TextureOptions

    options = options or PipelineOptions()
    progress = progress or null_progress()
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    spans, start = {}, 0.0
    for name, share in _STEPS:
        spans[name] = progress.sub(start, start + share)
        start += share
    summary = {"images": str(images), "out": str(out_dir), "steps": {}}
    started = time.perf_counter()

    photos = images
    if options.enhance:
        result = enhance_batch([images], out_dir / "enhanced", options.enhance_options or EnhanceOptions(),
                               spans["enhance"])
        summary["steps"]["enhance"] = {"processed": len(result.processed), "failed": result.failed,
                                       "seconds": round(result.seconds, 2)}
        if not result.processed:
            raise PipelineError(f"{images}: no photo could be enhanced")
        photos = out_dir / "enhanced"

    workspace = out_dir / "workspace"
    reconstruction = reconstruct(photos, workspace, options.reconstruct_options or ReconstructOptions(),
                                 spans["reconstruct"])
    summary["steps"]["reconstruct"] = {key: reconstruction.as_dict()[key] for key in (
        "registered", "images", "points", "rms_before", "rms_after", "seconds")}

    surface_options = SurfaceOptions(mesh=MeshOptions(depth=options.mesh_depth),
                                     texture=TextureOptions(page_size=options.page_size,
                                                            max_pages=options.max_pages))
    if not options.trim:
        surface_options.trim = None
    surface = build_surface(workspace, surface_options, spans["surface"], images_dir=photos)
    summary["steps"]["surface"] = surface

    if options.blender:
        summary["steps"]["blender"] = build_blend(workspace, Path(surface["textured_mesh"]), out_dir,
                                                  options, spans["blender"])
    summary["seconds"] = round(time.perf_counter() - started, 2)
    atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=2, default=str))
    progress.update(1.0, f"done: {out_dir / 'model.blend'}")
    return summary


def build_blend(workspace: Path, textured_obj: Path, out_dir: Path, options: PipelineOptions, progress) -> dict:
    """A new .blend with the reconstruction and the textured mesh, recoloured; saved and exported."""
    from . import blender_session
    blender_session.new_blend()
    result = build_scene(workspace, textured_obj, options, progress.sub(0.0, 0.85))
    progress.update(0.85, "saving model.blend")
    result["blend"] = str(blender_session.save_blend(out_dir / "model.blend"))
    if options.export_glb:
        progress.update(0.9, "exporting model.glb")
        result["glb"] = str(export_glb(result.pop("mesh_objects"), out_dir / "model.glb"))
    result.pop("mesh_objects", None)
    return result


def build_scene(workspace: Path, textured_obj: Path, options: PipelineOptions, progress, scene=None) -> dict:
    """Import the workspace's cameras and points and the textured mesh into ``scene``; recolour."""
    import bpy
    from . import blender_import
    from .blender_session import removed_on_error
    from .model_import import ImportOptions, load

    scene = scene or bpy.context.scene
    progress.update(0.05, "importing cameras and points")
    import_options = ImportOptions(path=str(workspace), import_meshes=False)
    plan = load(import_options, progress.sub(0.05, 0.3))
    with removed_on_error():  # a cancel included: nothing half-built stays in the user's file
        figures = blender_import.build(plan, import_options, scene)
        collection = bpy.data.collections[figures["collection"]]
        result = _add_textured_mesh(textured_obj, collection, figures, options, progress)
    progress.update(1.0, "scene built")
    return result


def _add_textured_mesh(textured_obj, collection, figures, options, progress) -> dict:
    import bpy
    from . import blender_textures
    from .recolour import RecolourError, RecolourOptions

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
        raise PipelineError(f"{textured_obj}: Blender's OBJ importer made no mesh")
    result = {"collection": collection.name, "cameras": figures.get("cameras"), "points": figures.get("points"),
              "mesh_faces": sum(len(obj.data.polygons) for obj in meshes), "mesh_objects": meshes,
              "warnings": []}

    if options.recolour:
        progress.update(0.5, "recolouring the textures together")
        try:
            recoloured, _ = blender_textures.recolour_objects(meshes, RecolourOptions(), progress.sub(0.5, 1.0))
        except RecolourError as error:  # the model stands without it; say so
            result["warnings"].append(f"textures not recoloured: {error}")
        else:
            recolour_figures = recoloured.as_dict()
            result["recolour"] = {key: recolour_figures[key] for key in (
                "images", "cast_before", "cast_after", "shift", "written", "backup", "backups")}
            result["warnings"] += [f"recolour: {warning}" for warning in recolour_figures["warnings"]]
    return result


def export_glb(objects, destination: Path) -> Path:
    """The given objects (with their textures) as one binary glTF, written atomically."""
    import bpy
    from .fileio import atomic_path
    view_layer = bpy.context.view_layer
    selected, active = set(bpy.context.selected_objects), view_layer.objects.active
    try:
        for obj in view_layer.objects:
            obj.select_set(obj in objects)
        with atomic_path(destination) as tmp:
            bpy.ops.export_scene.gltf(filepath=str(tmp), export_format="GLB", use_selection=True,
                                      export_yup=True, export_apply=True)
    finally:  # the user's selection is theirs
        for obj in view_layer.objects:
            obj.select_set(obj in selected)
        view_layer.objects.active = active
    return destination
