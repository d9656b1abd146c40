"""``python -m uw_addon pipeline [IMAGES] [--out DIR] ...``: the whole chain."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..blender.scene import SceneError
from ..cli import CommandError
from ..log import get_logger
from ..options import add_arguments
from ..pipeline import config
from ..pipeline.errors import PipelineError
from ..pipeline.run import SAMPLE_IMAGES, check_options, run_pipeline
from ..pipeline.stages import STAGE_NAMES, PipelineOptions
from ..progress import format_duration
from . import output_file, output_folder
from .reconstruct import add_sparse_quality, sparse_quality_settings

logger = get_logger(__name__)

HELP = (f"Run the whole chain ({', '.join(STAGE_NAMES)}), ending in a .blend and a .glb (no IMAGES: the "
        "underwater sample in samples/pool)")

# The stages' options the pipeline's command line offers besides its own: (table, key), each with
# its own flag; the dense stage's with "dense-" before theirs, as `reconstruct --dense` offers them.
STAGE_OPTIONS = (("dense", "quality"), ("dense", "jobs"), ("mesh", "depth"), ("texture", "page_size"),
                 ("texture", "max_pages"), ("reconstruct", "matcher"), ("web", "max_faces"), ("web", "page_size"),
                 ("cluster", "address"))
PREFIXED = {"dense": "--dense-"}


def configure(parser) -> None:
    parser.add_argument("images", nargs="?", help="folder of survey photos (default: the shipped sample)")
    parser.add_argument("--out", help="output folder (default: out/sample for the sample, else IMAGES/../uw_out)")
    # Left out of args unless given, so that a config file's value stands where the command line is silent.
    unset = argparse.SUPPRESS
    add_arguments(parser, PipelineOptions, dest_prefix="pipeline.",
                  defaults={d: unset for d in config.keys("pipeline")})
    for table, key in STAGE_OPTIONS:
        flags = {key: PREFIXED[table] + key.replace("_", "-")} if table in PREFIXED else None
        add_arguments(parser, config.SECTIONS_BY_TABLE[table], (key,), dest_prefix=f"{table}.", flags=flags,
                      defaults={key: unset})
    add_sparse_quality(parser, default=unset)
    parser.add_argument("--from", dest="from_stage", choices=STAGE_NAMES,
                        help="run this stage and every later one even when their records in OUT/stage_records "
                             "say they are up to date (default: skip the stages that are)")
    parser.add_argument("--until", dest="until_stage", choices=STAGE_NAMES,
                        help="stop after this stage (--from STAGE --until STAGE: run that one stage; "
                             "earlier stages that are not up to date run first; a stage that runs removes "
                             "the later stages' files, made from what it replaces)")
    parser.add_argument("--config", metavar="FILE.toml",
                        help="every stage's options from this file (--write-config makes one); "
                             "options given here override it")
    parser.add_argument("--write-config", metavar="FILE.toml",
                        help="write every option of every stage (the defaults, with --config and the options "
                             "given here on top) to this file, with a comment each, and stop")


def given_settings(args) -> dict:
    """{table: {key: value}} of the options given on the command line (checked by argparse)."""
    given = {}
    for dest, value in vars(args).items():
        table, dot, key = dest.rpartition(".")
        if dot and table in config.SECTIONS_BY_TABLE:
            given.setdefault(table, {})[key] = value
    if getattr(args, "sparse_quality", None):
        given.setdefault("reconstruct", {}).update(sparse_quality_settings(args.sparse_quality))
    return given


def settings_from_args(args) -> dict:
    """The pipeline's settings: the defaults, then ``--config``, then the command line's."""
    settings = config.defaults()
    if getattr(args, "config", None):
        settings = config.merge(settings, config.read_config(args.config))
    return config.merge(settings, given_settings(args))


def run(args, progress) -> dict:
    try:
        settings = settings_from_args(args)
    except config.ConfigError as error:
        raise CommandError(str(error)) from None
    options = config.options_from_settings(settings)
    options.from_stage, options.until_stage = args.from_stage, args.until_stage
    try:  # the whole run's options, before anything is written
        check_options(options)
    except PipelineError as error:
        raise CommandError(str(error)) from None
    if args.write_config:
        output_file(args.write_config, "--write-config")
        return {"config": str(config.write_config(args.write_config, settings))}
    if args.images:
        images = Path(args.images)
        out = Path(args.out) if args.out else images.resolve().parent / "uw_out"
    else:
        images = SAMPLE_IMAGES
        if not images.is_dir():
            raise CommandError(f"{images}: the sample is not here (it ships with the repository, "
                               "not the extension); give a folder of photos")
        out = Path(args.out) if args.out else Path.cwd() / "out" / "sample"
        logger.info(f"running on the shipped sample {images} into {out}")
    if not images.is_dir():
        raise CommandError(f"{images}: no such folder of photos")
    output_folder(out, "--out")
    try:
        summary = run_pipeline(images, out, options, progress)
    except (PipelineError, SceneError) as error:
        raise CommandError(str(error)) from None
    for failure in summary["steps"].get("enhance", {}).get("failed", []):  # the chain went on without them
        logger.warning(f"not enhanced, left out: {failure['error']}")
    return summary


# The files of a run the summary lists (when they are there), under the output folder.
SUMMARY_FILES = ("model.blend", "model.glb", "model_web.glb", "report.html", "summary.json")


def _stage_line(name: str, figures: dict) -> str:
    """One stage's key figures, in words."""
    get = figures.get
    if name == "enhance":
        failed = len(get("failed") or [])
        return f"{get('processed', 0)} photos enhanced" + (f", {failed} failed" if failed else "")
    if name == "reconstruct":
        text = f"{get('registered', 0)}/{get('images', 0)} photos registered, {get('points', 0)} points"
        if get("rms_after") is not None:
            text += f", reprojection {get('rms_after'):.2f} px"
        return text
    if name == "dense":
        skipped = len(get("skipped") or [])
        return (f"{get('depth_maps', 0)} depth maps, {get('fused_points', 0)} fused points ({get('method', '?')})"
                + (f", {skipped} photos without a map" if skipped else ""))
    if name == "surface":
        text = f"{get('mesh_faces', 0)} faces meshed ({get('mesh_source', '?')})"
        if get("faces_removed") is not None:
            text += f", {get('faces_removed')} trimmed"
        pages = get("texture_pages", 0)
        return text + f", {pages} texture page{'s' if pages != 1 else ''}, {get('faces_without_photo', 0)} faces unseen"
    if name == "blender":
        text = f"{get('cameras', 0)} cameras, {get('mesh_faces', 0)} faces"
        cast = (get("recolour") or {}).get("cast_before"), (get("recolour") or {}).get("cast_after")
        if all(cast):
            text += ", colour cast {:.1f} -> {:.1f}".format(*(sum(c * c for c in v) ** 0.5 for v in cast))
        return text
    if name == "web":
        return (f"{get('faces', 0)} faces (of {get('faces_before', 0)}), {get('pages', 0)} pages "
                f"of {get('page_size', 0)} texels, {get('bytes', 0) / 1e6:.1f} MB")
    return ""


def _time(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds < 60 else format_duration(seconds)


def _size(path: Path) -> str:
    size = path.stat().st_size
    return f"{size / 1e6:.1f} MB" if size >= 100_000 else f"{size / 1e3:.0f} kB"


def terminal_summary(summary: dict) -> str:
    """The end of a run on a terminal, one screen (at most 25 lines): each stage's key
    figures and time, and the files written. Empty for a ``--write-config`` result."""
    if "steps" not in summary:
        return ""
    out = Path(summary.get("out", "."))
    skipped = set(summary.get("skipped") or [])
    lines = [f"pipeline done in {_time(summary.get('seconds', 0))}: {out}"]
    for name, figures in summary["steps"].items():
        seconds = figures.get("seconds")
        when = "up to date" if name in skipped else "" if seconds is None else _time(seconds)
        lines.append(f"  {name:<12}{when:>11}  {_stage_line(name, figures)}")
    written = [(name, out / name) for name in SUMMARY_FILES if (out / name).is_file()]
    if written:
        lines.append("files:")
        lines += [f"  {name:<15}{_size(path):>9}" for name, path in written]
    return "\n".join(lines[:25])
