"""The whole chain, headless: photos in, ``model.blend`` and ``model.glb`` out.

    out/enhanced/         enhanced photos (same names, EXIF kept)
    out/workspace/        a standard COLMAP workspace (database, sparse/0, dense/ with the
                          depth maps and fused.ply, meshed-poisson.ply, textured/ mesh and
                          atlas pages)
    out/model.blend       cameras, point cloud and the trimmed, recoloured textured mesh
    out/model.glb         the textured mesh for the exhibition
    out/model_web.glb     with ``web``: its web variant (a face budget, smaller pages, Draco)
    out/summary.json      every stage's figures
    out/stage_records/    what each stage ran on and wrote (resume.py): a re-run
                          skips the stages that are up to date (``from_stage`` forces one,
                          ``until_stage`` stops after one)

Each stage is one core function, the one its CLI command and operator call (the blender and web
stages have no command of their own: `pipeline --from blender --until blender` runs one). The
mesh is trimmed before it is textured (no atlas space for the cocoon); the
recolouring works on the textured mesh's pages after import, in place (they are
this run's own files, and a backup is kept all the same).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import time
from pathlib import Path

from ..blender.scene import add_model, run_blender
from ..blender.web import run_web
from ..dense.stage import run_dense
from ..enhance.batch import run_enhance
from ..enhance.preview import before_after_files, preview_picture
from ..io.files import OutputPathError, atomic_write_text, check_output_folder
from ..io.images import PHOTO_SUFFIXES, write_image
from ..enhance.options import check_group_pattern
from ..executor import ClusterError, check_cluster
from ..log import get_logger
from ..options import validate
from ..progress import Cancelled, null_progress
from ..reconstruct.sfm import ReconstructError, list_photos, run_reconstruct
from ..reconstruct.top_view import write_top_view
from ..surface.build import run_surface
from .errors import PipelineError
from .report import PICTURES, REPORT, remove_stage_pictures, write_report
from .resume import FAILED, RECORDS, Resume, source_stats
from .stages import STAGES, PipelineOptions, planned_stages, resume_stages, surface_of

logger = get_logger(__name__)

# The sample that ships with the repository (not with the extension zip).
SAMPLE_IMAGES = Path(__file__).resolve().parents[2] / "samples" / "pool" / "images"


def run_pipeline(images, out_dir, options: PipelineOptions | None = None, progress=None, scene=None) -> dict:
    """Run every stage on ``images`` (a folder or files) into ``out_dir``; return the figures.

    Every option is checked and bad input (no photos, an output folder that is a file) is
    refused before any stage starts or anything is written; a run that fails leaves no empty
    output folder of its own making behind. With ``scene`` (the panel's: Blender's open scene)
    the blender stage puts the model into that scene; every stage before it must then be up
    to date (the panel runs them in a child process first)."""
    out_dir = Path(out_dir).resolve()
    options = options or PipelineOptions()
    check_options(options)
    try:
        check_output_folder(out_dir)
    except OutputPathError as error:
        raise PipelineError(str(error)) from None
    if Path(images).is_dir() and Path(images).resolve() == out_dir:
        raise PipelineError(f"--out {out_dir}: the photo folder itself; give the output a folder of its own "
                            "(inside the photo folder is fine: it is not searched for photos)")
    photos = source_photos(images, out_dir)
    if not photos:
        raise PipelineError(f"no photos ({', '.join(sorted(PHOTO_SUFFIXES))}) in {images} or its sub-folders")
    made = [folder for folder in (out_dir, *out_dir.parents) if not folder.exists()]
    try:
        return _run_steps(images, photos, out_dir, options, progress or null_progress(), scene)
    except BaseException:
        _remove_lone_bookkeeping(out_dir, made_folder=bool(made))
        for folder in made:  # innermost first; a folder with anything in it stays
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise


def check_options(options: PipelineOptions) -> None:
    """PipelineError naming the first option that is refused, or ``from_stage`` and ``until_stage``
    that are not stages of this run in order; nothing else is looked at."""
    try:
        validate(options)
        check_group_pattern(options.enhance_options.group_pattern)
    except ValueError as error:  # an OptionError, or the pattern that is no regular expression
        raise PipelineError(f"option {error}") from None
    if options.web and not options.blender:
        raise PipelineError("--web needs the blender stage (model_web.glb is made from model.blend): "
                            "leave out --no-blender")
    names = [name for name, _ in planned_stages(options)]
    for what, stage in (("from", options.from_stage), ("until", options.until_stage)):
        if stage is not None and stage not in names:
            raise PipelineError(f"--{what} {stage}: not a stage of this run (its stages: {', '.join(names)})")
    if options.from_stage and options.until_stage and names.index(options.until_stage) < names.index(
            options.from_stage):
        raise PipelineError(f"--until {options.until_stage} comes before --from {options.from_stage}")


def _remove_lone_bookkeeping(out_dir: Path, made_folder: bool) -> None:
    """After a failed run that wrote nothing but its bookkeeping (the report, the failed stage's
    marker), deletes all of it, so the folder goes as it came. The markers stay in a folder that
    was there before (the panel shows the failure from them), and the report beside them."""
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
    source = Path(images)
    if not source.is_dir():
        return [source]
    return [source.resolve() / name for name in list_photos(source.resolve(), exclude=[Path(out_dir).resolve()])]


def stage_states(out_dir, options: PipelineOptions, images) -> tuple[dict, dict]:
    """What a run with ``options`` on the photos ``images`` into ``out_dir`` would find, by the
    matching a run does: ({stage: NOT_RUN | DONE | STALE | FAILED}, {failed stage: why}), in
    run order. It reads the records and stats the files they name: nothing is written."""
    out_dir = Path(out_dir).resolve()
    resume = Resume(out_dir, resume_stages(options), source_stats(source_photos(images, out_dir)))
    states = resume.states()
    return states, {name: resume.failure(name) for name, state in states.items() if state == FAILED}


def _stage_works(images, out_dir: Path, options: PipelineOptions, summary: dict, scene) -> dict:
    """{stage: work(progress) -> figures}: each stage's one function on this run's folders."""
    photos = out_dir / "enhanced" if options.enhance else images
    workspace = out_dir / "workspace"

    def enhance(span):
        result = run_enhance([images], out_dir / "enhanced", options.enhance_options, span)
        if not result.processed:
            first = result.failed[0]["error"] if result.failed else "none found"
            raise PipelineError(f"{images}: no photo could be enhanced ({len(result.failed)} failed; "
                                f"first: {first})")
        return {"processed": len(result.processed), "failed": result.failed, "seconds": round(result.seconds, 2)}

    def reconstruct(span):
        try:
            reconstruction = run_reconstruct(photos, workspace, options.reconstruct_options, span)
        except ReconstructError as error:  # its advice, and ours: enhancing is the pipeline's first step
            advice = "; enhancing the photos may give more matches (leave enhancing on)" if (
                error.reason == "matches" and not options.enhance) else ""
            raise PipelineError(f"{error}{advice}") from None
        return {key: reconstruction.as_dict()[key] for key in (
            "registered", "images", "points", "rms_before", "rms_after", "seconds")}

    def dense(span):
        return run_dense(workspace / "dense", options.dense_options, span,  # no points: surface says so
                         options.cluster_options.address).as_dict()

    def surface(span):
        return run_surface(workspace, surface_of(options), span, images_dir=photos)

    def blender(span):
        textured = Path(summary["steps"]["surface"]["textured_mesh"])
        clear_recolour_backup(textured)
        if scene is None:
            return run_blender(workspace, textured, out_dir, blender_stage_options(options, out_dir), span,
                               renders=out_dir / PICTURES)
        return add_model(workspace, textured, out_dir, blender_stage_options(options, out_dir), span, scene,
                         renders=out_dir / PICTURES)

    def web(span):
        return run_web(Path(summary["steps"]["blender"]["blend"]), out_dir / "model_web.glb",
                       options.web_options, span)

    return {"enhance": enhance, "reconstruct": reconstruct, "dense": dense, "surface": surface,
            "blender": blender, "web": web}


def _check_cluster_of_run(resume: Resume, options: PipelineOptions) -> None:
    """PipelineError, before any stage, when the dense stage will run on a cluster that cannot be
    reached (a run whose dense stage is up to date or after its ``until_stage`` needs none)."""
    names = resume.names
    if options.cluster_options.address is None or "dense" not in names or resume.skip("dense"):
        return
    if options.until_stage is not None and names.index(options.until_stage) < names.index("dense"):
        return
    try:
        check_cluster(options.cluster_options.address)
    except ClusterError as error:
        raise PipelineError(str(error)) from None


def _run_steps(images, photo_files, out_dir: Path, options: PipelineOptions, progress, scene) -> dict:
    """The stages, in order, resumed from their records; ``photo_files`` are the source
    photos (listed once by :func:`run_pipeline`) whose sizes and times the records keep."""
    out_dir.mkdir(parents=True, exist_ok=True)
    spans, start = {}, 0.0
    for stage in STAGES:
        spans[stage.name] = progress.sub(start, start + stage.share, stage=stage.name)
        start += stage.share
    summary = {"images": str(images), "out": str(out_dir), "steps": {}}
    started = time.perf_counter()
    works = _stage_works(images, out_dir, options, summary, scene)
    resume = Resume(out_dir, resume_stages(options), source_stats(photo_files), options.from_stage)
    if scene is not None:
        native = [name for name in resume.names[:resume.names.index("blender")] if not resume.skip(name)]
        if native:
            raise PipelineError(f"{', '.join(native)}: not up to date; the stages before the blender stage run "
                                "in a child process first")
    _check_cluster_of_run(resume, options)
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
            if name == "blender" and scene is not None:  # the model as it stands into the open scene
                _add_model_as_it_stands(out_dir, summary, options, scene)
            _stage_pictures(name, out_dir, photo_files, options.enhance_options, missing_only=True)
            report()
        else:
            if name == resume.names[resume.first] and resume.why and name != options.from_stage:
                logger.info(f"{name}: runs: {resume.why}")
            try:
                figures = summary["steps"][name] = run_stage(resume, name, out_dir, lambda: works[name](spans[name]),
                                                             started=lambda: report(running=name))
            except BaseException:
                report(failed=name)
                raise
            errors = figures.pop("errors", None)  # files the panel's blender stage could not write
            if errors:
                summary["errors"] = [f"{path}: {error}" for path, error in errors]
                resume.fail(name, "; ".join(summary["errors"]))
            else:
                resume.finish(name, figures)
            _stage_pictures(name, out_dir, photo_files, options.enhance_options)
            write_summary(out_dir, summary)  # a run killed later still has this stage's figures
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


def _add_model_as_it_stands(out_dir: Path, summary: dict, options: PipelineOptions, scene) -> None:
    """The up-to-date model into ``scene``: model.blend and the pages are as the blender stage
    left them (recoloured), so nothing is recoloured again and no file is written."""
    brought = add_model(out_dir / "workspace", Path(summary["steps"]["surface"]["textured_mesh"]), out_dir,
                        dataclasses.replace(options, recolour=False), null_progress(), scene, save=False)
    figures = summary["steps"]["blender"]  # the record's, with what bringing it in found (a missing tile)
    figures["warnings"] = list(figures.get("warnings", ())) + [w for w in brought["warnings"]
                                                               if w not in figures.get("warnings", ())]


def _stage_pictures(name, out_dir: Path, photo_files, enhance_options, missing_only=False) -> None:
    """The report's pictures that plain Python makes after a stage (the Blender stage renders its
    own): three photos before and after enhancement, the sparse model from above. A picture that
    cannot be made is logged and left out; the report says it is missing."""
    folder = out_dir / PICTURES
    jobs = []  # (destination, how to make it)
    if name == "enhance" and photo_files:
        enhanced = {Path(path).name: path for path in (out_dir / "enhanced").rglob("*")}
        shown = [photo for photo in photo_files if Path(photo).name in enhanced]  # not one that failed
        for photo in sorted({shown[round(i * (len(shown) - 1) / 2)] for i in range(3)} if shown else ()):
            def make(destination, photo=photo):
                # Adams' preview redoes the enhancement with its histograms; another method's photos
                # are shown as the stage wrote them.
                write_image(destination, preview_picture(photo, enhance_options, 960)
                            if enhance_options.method == "adams" else
                            before_after_files(photo, enhanced[Path(photo).name], 960))
            jobs.append((folder / f"enhance_{Path(photo).stem}.png", make))
    elif name == "reconstruct":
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
    recolour_options = dataclasses.replace(options.recolour_options,
                                           picture=str(Path(out_dir) / PICTURES / "colour_cast.png"))
    return dataclasses.replace(options, recolour_options=recolour_options)


def clear_recolour_backup(textured_mesh) -> None:
    """Before the blender stage: the pages are the surface stage's own then (resume re-runs it
    whenever this stage runs again on pages it recoloured), so a backup left by an earlier,
    stopped recolouring holds nothing but stale links to them."""
    shutil.rmtree(Path(textured_mesh).parent / "uw_recolour_backup", ignore_errors=True)


def write_summary(out_dir, summary: dict) -> None:
    """``summary.json``: every stage's figures."""
    atomic_write_text(Path(out_dir) / "summary.json", json.dumps(summary, indent=2, default=str))
