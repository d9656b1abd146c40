"""The whole chain, headless: photos in, ``model.blend`` and ``model.glb`` out.

    out/enhanced/         enhanced photos (same names, EXIF kept)
    out/workspace/        a standard COLMAP workspace (database, sparse/0, dense/ with the
                          depth maps and fused.ply, meshed-poisson.ply, textured/ mesh and
                          atlas pages)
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

from .io.files import atomic_write_text
from .progress import null_progress

# The sample that ships with the repository (not with the extension zip).
SAMPLE_IMAGES = Path(__file__).resolve().parent.parent / "samples" / "pool" / "images"


class PipelineError(Exception):
    pass


@dataclasses.dataclass
class PipelineOptions:
    enhance: bool = True
    dense: bool = True                  # depth maps and fusion; False: mesh the sparse points
    dense_options: object = None        # dense.DenseOptions (defaults when None)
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
_STEPS = (("enhance", 0.05), ("reconstruct", 0.35), ("dense", 0.3), ("surface", 0.18), ("blender", 0.12))


def run_pipeline(images, out_dir, options: PipelineOptions | None = None, progress=None) -> dict:
    """Run every stage on ``images`` (a folder or files) into ``out_dir``; return the figures."""
    from .dense.stage import DenseOptions, run_dense
    from .enhance.batch import enhance_batch
    from .enhance.options import EnhanceOptions
    from .reconstruct.sfm import ReconstructError, ReconstructOptions, reconstruct
    from .surface.build import SurfaceOptions, build_surface
    from .surface.meshing import MeshOptions
    from .surface.texture import TextureOptions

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
    try:
        reconstruction = reconstruct(photos, workspace, options.reconstruct_options or ReconstructOptions(),
                                     spans["reconstruct"])
    except ReconstructError as error:  # its advice, and ours: enhancing is the pipeline's first step
        advice = "; enhancing the photos may give more matches (leave enhancing on)" if (
            error.reason == "matches" and not options.enhance) else ""
        raise PipelineError(f"{error}{advice}") from None
    summary["steps"]["reconstruct"] = {key: reconstruction.as_dict()[key] for key in (
        "registered", "images", "points", "rms_before", "rms_after", "seconds")}

    if options.dense:
        dense = run_dense(workspace / "dense", options.dense_options or DenseOptions(), spans["dense"])
        summary["steps"]["dense"] = dense.as_dict()  # no fused points: the surface says it fell back

    surface_options = SurfaceOptions(mesh=MeshOptions(depth=options.mesh_depth), use_dense=options.dense,
                                     texture=TextureOptions(page_size=options.page_size,
                                                            max_pages=options.max_pages))
    if not options.trim:
        surface_options.trim = None
    surface = build_surface(workspace, surface_options, spans["surface"], images_dir=photos)
    summary["steps"]["surface"] = surface

    if options.blender:
        from .blender.scene import build_blend
        summary["steps"]["blender"] = build_blend(workspace, Path(surface["textured_mesh"]), out_dir,
                                                  options, spans["blender"])
    summary["seconds"] = round(time.perf_counter() - started, 2)
    atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=2, default=str))
    progress.update(1.0, f"done: {out_dir / 'model.blend'}")
    return summary
