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
                          skips the stages that are up to date (``from_stage`` forces one,
                          ``until_stage`` stops after one)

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
from .progress import Cancelled, null_progress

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
    until_stage: str | None = None      # stop after this stage (with from_stage the same: run that stage alone)
    surface_options: object = None      # surface.SurfaceOptions (None: from mesh_depth, page_size, max_pages)
    recolour_options: object = None     # recolour.RecolourOptions (defaults when None)
    shading: str = "principled"         # the model's material: "principled" (lit, no shine) or "unlit" (emissive)


SHADINGS = ("principled", "unlit")  # blender.scene.shade_photo_material's
STAGE_NAMES = ("enhance", "reconstruct", "dense", "surface", "blender", "web")

# Share of the progress bar each step takes (measured on the sample, roughly).
_STEPS = (("enhance", 0.05), ("reconstruct", 0.35), ("dense", 0.3), ("surface", 0.18), ("blender", 0.09),
          ("web", 0.03))


def run_pipeline(images, out_dir, options: PipelineOptions | None = None, progress=None) -> dict:
    """Run every stage on ``images`` (a folder or files) into ``out_dir``; return the figures.

    Bad input (no photos, an output folder that is a file) is refused before anything is
    written; a run that fails leaves no empty output folder of its own making behind."""
    from .io.images import PHOTO_SUFFIXES

    out_dir = Path(out_dir).resolve()
    if options is not None and options.shading not in SHADINGS:  # before hours of work, not in its last stage
        raise PipelineError(f"shading {options.shading!r}: one of {', '.join(SHADINGS)}")
    try:
        check_output_folder(out_dir)
    except OutputPathError as error:
        raise PipelineError(str(error)) from None
    options = options or PipelineOptions()
    _check_stages(options)
    photos = source_photos(images, out_dir)
    if not photos:
        raise PipelineError(f"no photos ({', '.join(sorted(PHOTO_SUFFIXES))}) in {images} or its sub-folders")
    made = [folder for folder in (out_dir, *out_dir.parents) if not folder.exists()]
    try:
        return _run_steps(images, photos, out_dir, options, progress or null_progress())
    except BaseException:
        _remove_lone_bookkeeping(out_dir, made_folder=bool(made))
        for folder in made:  # innermost first; a folder with anything in it stays
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise


def _remove_lone_bookkeeping(out_dir: Path, made_folder: bool) -> None:
    """After a failed run that wrote nothing but its bookkeeping (the report, the failed stage's
    marker): none of it stays, so the folder goes as it came. The markers stay in a folder that
    was there before (the panel shows the failure from them), and the report beside them."""
    import shutil

    from .report import PICTURES, REPORT
    from .resume import RECORDS
    records = out_dir / RECORDS
    with contextlib.suppress(OSError):
        contents = {path.name for path in out_dir.iterdir()} if out_dir.is_dir() else set()
        if not contents or not contents <= {REPORT, PICTURES, RECORDS}:
            return
        if RECORDS in contents:
            if not made_folder or not all(p.name.endswith(".started.json") for p in records.iterdir()):
                return
            for marker in records.iterdir():
                marker.unlink()
            records.rmdir()
        (out_dir / REPORT).unlink(missing_ok=True)
        shutil.rmtree(out_dir / PICTURES, ignore_errors=True)


def source_photos(images, out_dir) -> list:
    """The source photos of a run on ``images`` (a folder, searched without ``out_dir``, or one file)."""
    from .reconstruct.sfm import list_photos
    source = Path(images)
    if not source.is_dir():
        return [source]
    return [source.resolve() / name for name in list_photos(source.resolve(), exclude=[Path(out_dir).resolve()])]


def _resolved(options: PipelineOptions) -> dict:
    """Each stage's options object, the defaults where ``options`` leaves one out."""
    from .dense.stage import DenseOptions
    from .enhance.options import EnhanceOptions
    from .reconstruct.sfm import ReconstructOptions
    from .surface.build import SurfaceOptions
    from .surface.meshing import MeshOptions
    from .surface.texture import TextureOptions

    surface_options = options.surface_options or SurfaceOptions(
        mesh=MeshOptions(depth=options.mesh_depth), use_dense=options.dense,
        texture=TextureOptions(page_size=options.page_size, max_pages=options.max_pages))
    if not options.trim:
        surface_options.trim = None
    resolved = {"enhance": options.enhance_options or EnhanceOptions(),
                "reconstruct": options.reconstruct_options or ReconstructOptions(),
                "dense": options.dense_options or DenseOptions(), "surface": surface_options}
    if options.blender and options.web:
        from .blender.web import WebOptions
        resolved["web"] = options.web_options or WebOptions()
    return resolved


def _stages(options: PipelineOptions) -> list:
    """[(stage, what its record compares)] of a run with ``options``, in run order."""
    resolved = _resolved(options)
    stages = []
    if options.enhance:
        stages.append(("enhance", resolved["enhance"]))
    stages.append(("reconstruct", {"options": resolved["reconstruct"], "enhanced": options.enhance}))
    if options.dense:
        stages.append(("dense", resolved["dense"]))
    stages.append(("surface", resolved["surface"]))
    if options.blender:
        stages.append(("blender", {"recolour": options.recolour, "recolour_options": options.recolour_options,
                                   "export_glb": options.export_glb, "shading": options.shading}))
    if "web" in resolved:
        stages.append(("web", resolved["web"]))
    return stages


# The dense stage writes the workspace's stereo/*.cfg afresh (undistortion wrote them first).
_REWRITES = {"dense": ["workspace/dense/stereo/*.cfg"]}


def resume_stages(options: PipelineOptions) -> list:
    """The stages of a run with ``options`` as :class:`uw_addon.resume.Resume` takes them."""
    return [(name, _as_record(what), _REWRITES.get(name, ())) for name, what in _stages(options)]


def _check_stages(options: PipelineOptions) -> None:
    """``from_stage`` and ``until_stage`` name stages of this run, in order."""
    names = [name for name, _ in _stages(options)]
    for what, stage in (("from", options.from_stage), ("until", options.until_stage)):
        if stage is not None and stage not in names:
            raise PipelineError(f"--{what} {stage}: not a stage of this run (its stages: {', '.join(names)})")
    if options.from_stage and options.until_stage and names.index(options.until_stage) < names.index(
            options.from_stage):
        raise PipelineError(f"--until {options.until_stage} comes before --from {options.from_stage}")


def _run_steps(images, photo_files, out_dir: Path, options: PipelineOptions, progress) -> dict:
    """The stages, in order, resumed from their records; ``photo_files`` are the source
    photos (listed once by :func:`run_pipeline`) whose sizes and times the records keep."""
    from .dense.stage import run_dense
    from .enhance.batch import enhance_batch
    from .reconstruct.sfm import ReconstructError, reconstruct
    from .report import PICTURES, write_report
    from .resume import Resume, source_stats
    from .surface.build import build_surface

    out_dir.mkdir(parents=True, exist_ok=True)
    spans, start = {}, 0.0
    for name, share in _STEPS:
        spans[name] = progress.sub(start, start + share, stage=name)
        start += share
    summary = {"images": str(images), "out": str(out_dir), "steps": {}}
    started = time.perf_counter()

    photos = out_dir / "enhanced" if options.enhance else images
    workspace = out_dir / "workspace"
    resolved = _resolved(options)

    def run_enhance(span):
        result = enhance_batch([images], out_dir / "enhanced", resolved["enhance"], span)
        if not result.processed:
            first = result.failed[0]["error"] if result.failed else "none found"
            raise PipelineError(f"{images}: no photo could be enhanced ({len(result.failed)} failed; "
                                f"first: {first})")
        return {"processed": len(result.processed), "failed": result.failed, "seconds": round(result.seconds, 2)}

    def run_reconstruct(span):
        try:
            reconstruction = reconstruct(photos, workspace, resolved["reconstruct"], span)
        except ReconstructError as error:  # its advice, and ours: enhancing is the pipeline's first step
            advice = "; enhancing the photos may give more matches (leave enhancing on)" if (
                error.reason == "matches" and not options.enhance) else ""
            raise PipelineError(f"{error}{advice}") from None
        return {key: reconstruction.as_dict()[key] for key in (
            "registered", "images", "points", "rms_before", "rms_after", "seconds")}

    def run_dense_stage(span):
        return run_dense(workspace / "dense", resolved["dense"], span).as_dict()  # no fused points: surface says so

    def run_surface(span):
        return build_surface(workspace, resolved["surface"], span, images_dir=photos)

    def run_blender(span):
        from .blender.scene import build_blend
        textured = Path(summary["steps"]["surface"]["textured_mesh"])
        clear_recolour_backup(textured)
        return build_blend(workspace, textured, out_dir, blender_stage_options(options, out_dir), span,
                           renders=out_dir / PICTURES)

    def run_web(span):
        from .blender.web import export_web_glb
        return export_web_glb(Path(summary["steps"]["blender"]["blend"]), out_dir / "model_web.glb",
                              resolved["web"], span)

    works = {"enhance": run_enhance, "reconstruct": run_reconstruct, "dense": run_dense_stage,
             "surface": run_surface, "blender": run_blender, "web": run_web}
    resume = Resume(out_dir, resume_stages(options), source_stats(photo_files), options.from_stage)
    notes = {} if options.blender else {
        "surface": ["renders of the model and the colour cast come from the Blender stage, which this run "
                    "leaves out (no Blender)"]}

    def report(running=None, failed=None):
        try:
            write_report(out_dir, summary, resume.names, notes, running, failed)
        except Exception as error:  # the report is for watching; the run goes on without it
            logger.warning(f"{out_dir / 'report.html'}: not written: {error}")

    summary["skipped"] = []
    for name in resume.names:
        if resume.skip(name):
            logger.info(f"{name}: skipped, up to date (its record {out_dir / 'stage_records' / name}.json "
                        f"matches and its outputs are intact; --from {name} runs it again)")
            spans[name].update(1.0, f"{name}: up to date, skipped")
            summary["steps"][name] = resume.figures(name)
            summary["skipped"].append(name)
            _stage_pictures(name, out_dir, photo_files, resolved["enhance"], missing_only=True)
            report()
        else:
            try:
                figures = summary["steps"][name] = run_stage(resume, name, out_dir, lambda: works[name](spans[name]),
                                                             started=lambda: report(running=name))
            except BaseException:
                report(failed=name)
                raise
            resume.finish(name, figures)
            _stage_pictures(name, out_dir, photo_files, resolved["enhance"])
            report()
        if name == options.until_stage:
            summary["stopped_after"] = name
            logger.info(f"stopped after {name} (--until {name})")
            break

    summary["seconds"] = round(time.perf_counter() - started, 2)
    write_summary(out_dir, summary)
    report()
    last = out_dir / "model.blend" if "blender" in summary["steps"] else \
        summary["steps"].get("surface", {}).get("textured_mesh") or out_dir
    progress.update(1.0, f"done: {last}")
    return summary


def _stage_pictures(name, out_dir: Path, photo_files, enhance_options, missing_only=False) -> None:
    """The report's pictures that plain Python makes after a stage (the Blender stage renders its
    own): three photos before and after enhancement, the sparse model from above. A picture that
    cannot be made is logged and left out; the report says it is missing."""
    from .report import PICTURES
    folder = out_dir / PICTURES
    jobs = []  # (destination, how to make it)
    if name == "enhance" and photo_files:
        from .enhance.preview import before_after_files, preview_picture
        from .io.images import write_image
        enhanced = {Path(path).name: path for path in (out_dir / "enhanced").rglob("*")}
        for photo in sorted({photo_files[round(i * (len(photo_files) - 1) / 2)] for i in range(3)}):
            def make(destination, photo=photo):
                # Adams' preview redoes the enhancement with its histograms; another method's photos
                # are shown as the stage wrote them.
                write_image(destination, preview_picture(photo, enhance_options, 960)
                            if enhance_options.method == "adams" else
                            before_after_files(photo, enhanced[Path(photo).name], 960))
            jobs.append((folder / f"enhance_{Path(photo).stem}.png", make))
    elif name == "reconstruct":
        from .reconstruct.top_view import write_top_view
        jobs.append((folder / "top_view.png",
                     lambda destination: write_top_view(out_dir / "workspace" / "sparse" / "0", destination)))
    for destination, make in jobs:
        if missing_only and destination.is_file():
            continue
        try:
            make(destination)
        except Exception as error:
            logger.warning(f"{name}: {destination.name} for the report not made: {error}")


def run_stage(resume, name: str, out_dir: Path, work, started=None) -> dict:
    """Stage ``name``, which is not up to date, under its record (CLI and panel): the record
    marked as started, none of the last run's pictures of it left beside this run's figures,
    then ``started()`` (if given) and ``work()``, whose figures get the stage's ``"seconds"``.
    Anything raised marks the record failed, with the reason ("cancelled" for a cancel), and
    goes on up. The caller finishes the record (``resume.finish``) when the figures are good."""
    from .report import remove_stage_pictures
    resume.start(name)
    remove_stage_pictures(out_dir, name)
    if started is not None:
        started()
    began = time.perf_counter()
    try:
        figures = work()
    except BaseException as error:
        resume.fail(name, "cancelled" if isinstance(error, (Cancelled, KeyboardInterrupt))
                    else str(error) or type(error).__name__)
        raise
    figures.setdefault("seconds", round(time.perf_counter() - began, 2))
    return figures


def blender_stage_options(options: PipelineOptions, out_dir: Path) -> PipelineOptions:
    """``options`` with the report's colour-cast picture asked of the recolouring, as the
    blender stage runs it (CLI and panel). The picture is not an option the stage's record
    compares: the record is of ``options``."""
    from .recolour.options import RecolourOptions
    from .report import PICTURES
    recolour_options = dataclasses.replace(options.recolour_options or RecolourOptions(),
                                           picture=str(Path(out_dir) / PICTURES / "colour_cast.png"))
    return dataclasses.replace(options, recolour_options=recolour_options)


def clear_recolour_backup(textured_mesh) -> None:
    """Before the blender stage: the pages are the surface stage's own then (resume re-runs it
    whenever this stage runs again on pages it recoloured), so a backup left by an earlier,
    stopped recolouring holds nothing but stale links to them."""
    import shutil
    shutil.rmtree(Path(textured_mesh).parent / "uw_recolour_backup", ignore_errors=True)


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
