"""The whole chain, headless: photos in, ``model.blend`` and ``model.glb`` out.

    out/enhanced/         enhanced photos (same names, EXIF kept)
    out/workspace/        a standard COLMAP workspace (database, sparse/0, dense/ with the
                          depth maps and fused.ply, meshed-poisson.ply, textured/ mesh and
                          atlas pages)
    out/model.blend       cameras, point cloud and the trimmed, recoloured textured mesh
    out/model.glb         the textured mesh for the exhibition
    out/model_web.glb     with ``web``: its web variant (a face budget, smaller pages, Draco)
    out/summary.json      every stage's figures
    out/stage_records/    what each stage ran on and wrote (uw_addon/resume.py): a re-run
                          skips the stages that are up to date (``from_stage`` forces one)

Each step calls the same core function as its own CLI stage and operator. The
mesh is trimmed before it is textured (no atlas space for the cocoon); the
recolouring works on the textured mesh's pages after import, in place (they are
this run's own files, and a backup is kept all the same).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from pathlib import Path

from .io.files import OutputPathError, atomic_write_text, check_output_folder
from .log import get_logger
from .progress import null_progress

logger = get_logger(__name__)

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
    web: bool = False                   # also model_web.glb: a face budget, smaller pages, Draco
    web_options: object = None          # blender.web.WebOptions (defaults when None)
    from_stage: str | None = None       # run this stage (STAGE_NAMES) and every later one even when up to date
    surface_options: object = None      # surface.SurfaceOptions (None: from mesh_depth, page_size, max_pages)
    recolour_options: object = None     # recolour.RecolourOptions (defaults when None)


STAGE_NAMES = ("enhance", "reconstruct", "dense", "surface", "blender", "web")

# Share of the progress bar each step takes (measured on the sample, roughly).
_STEPS = (("enhance", 0.05), ("reconstruct", 0.35), ("dense", 0.3), ("surface", 0.18), ("blender", 0.09),
          ("web", 0.03))


def run_pipeline(images, out_dir, options: PipelineOptions | None = None, progress=None) -> dict:
    """Run every stage on ``images`` (a folder or files) into ``out_dir``; return the figures.

    Bad input (no photos, an output folder that is a file) is refused before anything is
    written; a run that fails leaves no empty output folder of its own making behind."""
    from .io.images import PHOTO_SUFFIXES
    from .reconstruct.sfm import list_photos

    out_dir = Path(out_dir).resolve()
    try:
        check_output_folder(out_dir)
    except OutputPathError as error:
        raise PipelineError(str(error)) from None
    source = Path(images)
    photos = [source.resolve() / name for name in list_photos(source.resolve(), exclude=[out_dir])] \
        if source.is_dir() else [source]
    if not photos:
        raise PipelineError(f"no photos ({', '.join(sorted(PHOTO_SUFFIXES))}) in {images} or its sub-folders")
    made = [folder for folder in (out_dir, *out_dir.parents) if not folder.exists()]
    try:
        return _run_steps(images, photos, out_dir, options or PipelineOptions(), progress or null_progress())
    except BaseException:
        for folder in made:  # innermost first; a folder with anything in it stays
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise


def _run_steps(images, photo_files, out_dir: Path, options: PipelineOptions, progress) -> dict:
    """The stages, in order, resumed from their records; ``photo_files`` are the source
    photos (listed once by :func:`run_pipeline`) whose sizes and times the records keep."""
    from .dense.stage import DenseOptions, run_dense
    from .enhance.batch import enhance_batch
    from .enhance.options import EnhanceOptions
    from .reconstruct.sfm import ReconstructError, ReconstructOptions, reconstruct
    from .resume import Resume, source_stats
    from .surface.build import SurfaceOptions, build_surface
    from .surface.meshing import MeshOptions
    from .surface.texture import TextureOptions

    out_dir.mkdir(parents=True, exist_ok=True)
    spans, start = {}, 0.0
    for name, share in _STEPS:
        spans[name] = progress.sub(start, start + share, stage=name)
        start += share
    summary = {"images": str(images), "out": str(out_dir), "steps": {}}
    started = time.perf_counter()

    photos = out_dir / "enhanced" if options.enhance else images
    workspace = out_dir / "workspace"
    enhance_options = options.enhance_options or EnhanceOptions()
    reconstruct_options = options.reconstruct_options or ReconstructOptions()
    dense_options = options.dense_options or DenseOptions()
    surface_options = options.surface_options or SurfaceOptions(
        mesh=MeshOptions(depth=options.mesh_depth), use_dense=options.dense,
        texture=TextureOptions(page_size=options.page_size, max_pages=options.max_pages))
    if not options.trim:
        surface_options.trim = None

    def run_enhance(span):
        result = enhance_batch([images], out_dir / "enhanced", enhance_options, span)
        if not result.processed:
            first = result.failed[0]["error"] if result.failed else "none found"
            raise PipelineError(f"{images}: no photo could be enhanced ({len(result.failed)} failed; "
                                f"first: {first})")
        return {"processed": len(result.processed), "failed": result.failed, "seconds": round(result.seconds, 2)}

    def run_reconstruct(span):
        try:
            reconstruction = reconstruct(photos, workspace, reconstruct_options, span)
        except ReconstructError as error:  # its advice, and ours: enhancing is the pipeline's first step
            advice = "; enhancing the photos may give more matches (leave enhancing on)" if (
                error.reason == "matches" and not options.enhance) else ""
            raise PipelineError(f"{error}{advice}") from None
        return {key: reconstruction.as_dict()[key] for key in (
            "registered", "images", "points", "rms_before", "rms_after", "seconds")}

    def run_dense_stage(span):
        return run_dense(workspace / "dense", dense_options, span).as_dict()  # no fused points: surface says so

    def run_surface(span):
        return build_surface(workspace, surface_options, span, images_dir=photos)

    def run_blender(span):
        import shutil

        from .blender.scene import build_blend
        # The pages are the surface stage's own here (resume re-runs it whenever this stage
        # runs again on pages it recoloured), so a backup left by an earlier, stopped
        # recolouring holds nothing but stale links to them.
        textured = Path(summary["steps"]["surface"]["textured_mesh"])
        shutil.rmtree(textured.parent / "uw_recolour_backup", ignore_errors=True)
        return build_blend(workspace, textured, out_dir, options, span)

    def run_web(span):
        from .blender.web import export_web_glb
        return export_web_glb(Path(summary["steps"]["blender"]["blend"]), out_dir / "model_web.glb",
                              web_options, span)

    stages = []  # (name, what its record compares, how it runs)
    if options.enhance:
        stages.append(("enhance", enhance_options, run_enhance))
    stages.append(("reconstruct", {"options": reconstruct_options, "enhanced": options.enhance}, run_reconstruct))
    if options.dense:
        stages.append(("dense", dense_options, run_dense_stage))
    stages.append(("surface", surface_options, run_surface))
    if options.blender:
        stages.append(("blender", {"recolour": options.recolour, "recolour_options": options.recolour_options,
                                   "export_glb": options.export_glb}, run_blender))
    if options.blender and options.web:
        from .blender.web import WebOptions
        web_options = options.web_options or WebOptions()
        stages.append(("web", web_options, run_web))

    sources = source_stats(photo_files)
    # The dense stage writes the workspace's stereo/*.cfg afresh (undistortion wrote them first).
    rewrites = {"dense": ["workspace/dense/stereo/*.cfg"]}
    resume = Resume(out_dir, [(name, _as_record(what), rewrites.get(name, ())) for name, what, _ in stages],
                    sources, options.from_stage)
    summary["skipped"] = []
    for name, _, work in stages:
        if resume.skip(name):
            logger.info(f"{name}: skipped, up to date (its record {out_dir / 'stage_records' / name}.json "
                        f"matches and its outputs are intact; --from {name} runs it again)")
            spans[name].update(1.0, f"{name}: up to date, skipped")
            summary["steps"][name] = resume.figures(name)
            summary["skipped"].append(name)
            continue
        resume.start(name)
        stage_started = time.perf_counter()
        figures = work(spans[name])
        figures.setdefault("seconds", round(time.perf_counter() - stage_started, 2))  # the stage's own, if it has one
        summary["steps"][name] = figures
        resume.finish(name, figures)

    summary["seconds"] = round(time.perf_counter() - started, 2)
    write_summary(out_dir, summary)
    textured_mesh = summary["steps"]["surface"]["textured_mesh"]
    progress.update(1.0, f"done: {out_dir / 'model.blend' if options.blender else textured_mesh}")
    return summary


def _as_record(value):
    """Options (dataclasses, nested) as plain data for a stage record."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if isinstance(value, dict):
        return {key: _as_record(item) for key, item in value.items()}
    return value


def write_summary(out_dir, summary: dict) -> None:
    """``summary.json``: every stage's figures."""
    atomic_write_text(Path(out_dir) / "summary.json", json.dumps(summary, indent=2, default=str))
