"""``python -m uw_addon enhance SRC... --out DIR``: the enhance stage on the command line."""

from __future__ import annotations

from pathlib import Path

from ..cli import CommandError
from ..enhance.batch import run_enhance
from ..enhance.noise_aware import calibrate_fpn, save_fpn
from ..enhance.options import EnhanceOptions
from ..enhance.preview import write_preview
from ..io.images import IMAGE_SUFFIXES, ImageError
from ..log import get_logger
from ..options import add_arguments, declared, from_args
from . import output_file, output_folder

logger = get_logger(__name__)

HELP = "Enhance photos before reconstruction (Adams local enhancement, or the noise-aware method)"


def configure(parser):
    parser.add_argument("sources", nargs="*", metavar="SRC", help="photos and/or folders of photos")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder (same names, same format, EXIF kept)")
    add_arguments(parser, EnhanceOptions, ADAMS_AND_FILES)
    parser.add_argument("--preview", metavar="PHOTO",
                        help="write before/after and the L histograms of PHOTO as a PNG (Adams method)")
    parser.add_argument("--preview-png", metavar="PNG", help="where the preview goes (default: beside --out)")
    group = parser.add_argument_group("noise-aware method (Aldeeb & Hellwich)")
    add_arguments(group, EnhanceOptions, NOISE_AWARE)
    group.add_argument("--make-fpn", metavar="STOPS_DIR",
                       help="calibrate the FPN from STOPS_DIR (one sub-folder of flat-field images per "
                            "exposure stop) and write it to --fpn")


# The noise-aware method's options, in their own help group; the others before them.
NOISE_AWARE = ("fpn_file", "group", "group_pattern", "band", "window", "bins", "noise_cap")
ADAMS_AND_FILES = tuple(d.name for d in declared(EnhanceOptions) if d.name not in NOISE_AWARE)


def options_from_args(args) -> EnhanceOptions:
    return from_args(EnhanceOptions, args)


def run(args, progress):
    options = options_from_args(args)
    try:
        options.validate()
    except ValueError as error:
        raise CommandError(str(error)) from None
    output_folder(args.out, "--out")  # before any work: a file there would fail every photo
    if args.preview_png:
        output_file(args.preview_png, "--preview-png")
    if args.make_fpn and args.fpn_file:
        output_file(args.fpn_file, "--fpn")
    result = {}
    if args.make_fpn:
        result["fpn"] = _make_fpn(args, progress)
    if args.preview:
        png = Path(args.preview_png) if args.preview_png else (
            Path(args.out).with_name(Path(args.out).name + "_previews") / f"{Path(args.preview).stem}.png")
        try:
            result["preview"] = str(write_preview(args.preview, png, options))
        except ImageError as error:
            raise CommandError(str(error)) from None
    if not args.sources:
        if result:
            return result
        raise CommandError("no photos given (SRC...)")
    try:
        batch = run_enhance(args.sources, args.out, options, progress)
    except ValueError as error:
        raise CommandError(str(error)) from None
    result.update(batch.as_dict())
    for failure in batch.failed:  # each reason on stderr, at every loudness (also in --json's figures)
        logger.error(failure["error"])
    if not batch.processed and not batch.failed:
        raise CommandError(f"no photos ({', '.join(sorted(IMAGE_SUFFIXES))}) found in {' '.join(args.sources)}")
    return result


def _make_fpn(args, progress):
    if not args.fpn_file:
        raise CommandError("--make-fpn needs --fpn FILE.npz to write the calibration to")
    root = Path(args.make_fpn)
    stops = [sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
             for folder in sorted(root.iterdir()) if folder.is_dir()] if root.is_dir() else []
    try:
        fpn = calibrate_fpn(stops, progress=progress.sub(0.0, 0.2) if args.sources else progress)
    except (ValueError, ImageError) as error:
        raise CommandError(f"{root}: {error}") from None
    return str(save_fpn(args.fpn_file, fpn))
