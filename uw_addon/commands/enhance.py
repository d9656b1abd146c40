"""``python -m uw_addon enhance SRC... --out DIR``: the enhance stage on the command line."""

from __future__ import annotations

from pathlib import Path

from ..cli import CommandError
from ..enhance.batch import default_jobs, enhance_batch
from ..enhance.options import METHODS, EnhanceOptions
from ..enhance.preview import write_preview
from ..io.images import IMAGE_SUFFIXES, ImageError
from ..log import get_logger
from . import JPEG_QUALITY, number_in, output_file, output_folder

logger = get_logger(__name__)

HELP = "Enhance photos before reconstruction (Adams local enhancement, or the noise-aware method)"


def configure(parser):
    d = EnhanceOptions()
    parser.add_argument("sources", nargs="*", metavar="SRC", help="photos and/or folders of photos")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder (same names, same format, EXIF kept)")
    parser.add_argument("--method", choices=METHODS, default=d.method)
    parser.add_argument("--tile", type=int, default=d.tile, help="CLAHE tile grid, tiles per side (16)")
    parser.add_argument("--clip-limit", type=float, default=d.clip_limit, help="CLAHE clip limit (1.0)")
    parser.add_argument("--no-mask", action="store_true",
                        help="grey-world statistics over the whole photo, not the OTSU mask")
    parser.add_argument("--mask-side", choices=("bright", "dark"), default=d.mask_side,
                        help="which side of the OTSU threshold is the mask (bright)")
    parser.add_argument("--strength", type=float, default=d.strength,
                        help="colour shift strength, 0..2 (1 = mask means to neutral)")
    parser.add_argument("--suffix", default=d.suffix,
                        help="append to output names; needed to write into the input folder")
    parser.add_argument("--jobs", type=int, default=1, help=f"worker processes (this machine: up to {default_jobs()})")
    parser.add_argument("--jpeg-quality", type=JPEG_QUALITY, default=d.jpeg_quality,
                        help=f"quality of JPEG outputs, 1..100 (default {d.jpeg_quality})")
    parser.add_argument("--preview", metavar="PHOTO",
                        help="write before/after and the L histograms of PHOTO as a PNG (Adams method)")
    parser.add_argument("--preview-png", metavar="PNG", help="where the preview goes (default: beside --out)")
    group = parser.add_argument_group("noise-aware method (Aldeeb & Hellwich)")
    group.add_argument("--fpn", metavar="NPZ", help="fixed-pattern-noise calibration to apply (or to write)")
    group.add_argument("--make-fpn", metavar="STOPS_DIR",
                       help="calibrate the FPN from STOPS_DIR (one sub-folder of flat-field images per "
                            "exposure stop) and write it to --fpn")
    group.add_argument("--group", choices=("subfolder", "pattern"), default=d.group,
                       help="exposures of a viewpoint: one sub-folder each, or a file-name pattern")
    group.add_argument("--group-pattern", default=d.group_pattern,
                       help="regular expression on the file stem; group 1 names the viewpoint")
    group.add_argument("--band", choices=("green", "L"), default=d.band)
    group.add_argument("--window", type=number_in(int, 3, what="pixels"), default=d.window,
                       help="sliding window side in pixels (3 or more)")


def options_from_args(args) -> EnhanceOptions:
    return EnhanceOptions(method=args.method, tile=args.tile, clip_limit=args.clip_limit,
                          use_mask=not args.no_mask, mask_side=args.mask_side, strength=args.strength,
                          suffix=args.suffix, jobs=args.jobs, jpeg_quality=args.jpeg_quality,
                          fpn_file=args.fpn, group=args.group, group_pattern=args.group_pattern,
                          band=args.band, window=args.window)


def run(args, progress):
    options = options_from_args(args)
    try:
        options.validate()
    except ValueError as error:
        raise CommandError(str(error)) from None
    output_folder(args.out, "--out")  # before any work: a file there would fail every photo
    if args.preview_png:
        output_file(args.preview_png, "--preview-png")
    if args.make_fpn and args.fpn:
        output_file(args.fpn, "--fpn")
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
        batch = enhance_batch(args.sources, args.out, options, progress)
    except ValueError as error:
        raise CommandError(str(error)) from None
    result.update(batch.as_dict())
    for failure in batch.failed:  # each reason on stderr, at every loudness (also in --json's figures)
        logger.error(failure["error"])
    if not batch.processed and not batch.failed:
        raise CommandError(f"no photos ({', '.join(sorted(IMAGE_SUFFIXES))}) found in {' '.join(args.sources)}")
    return result


def _make_fpn(args, progress):
    from ..enhance.noise_aware import calibrate_fpn, save_fpn
    if not args.fpn:
        raise CommandError("--make-fpn needs --fpn FILE.npz to write the calibration to")
    root = Path(args.make_fpn)
    stops = [sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
             for folder in sorted(root.iterdir()) if folder.is_dir()] if root.is_dir() else []
    try:
        fpn = calibrate_fpn(stops, progress=progress.sub(0.0, 0.2) if args.sources else progress)
    except (ValueError, ImageError) as error:
        raise CommandError(f"{root}: {error}") from None
    return str(save_fpn(args.fpn, fpn))
