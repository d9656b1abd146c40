"""``python -m uw_addon recolour``: global grey world over an object's texture images, in place."""

from __future__ import annotations

from ..log import get_logger
from . import JPEG_QUALITY, number_in, output_file, output_folder

logger = get_logger(__name__)

HELP = "Global grey-world recolouring of an object's texture images, in place (with backup and --restore)"


def configure(parser):
    parser.add_argument("--blend", help=".blend file to open (inside a Blender binary: the open file)")
    parser.add_argument("--object", action="append", default=[], metavar="NAME",
                        help="mesh object whose base-colour textures are recoloured (repeatable; "
                             "default: every object imported as a textured mesh, uw_role='mesh')")
    parser.add_argument("--save", action="store_true",
                        help="save the .blend afterwards (needed for packed images; files change in place anyway)")
    parser.add_argument("--restore", action="store_true",
                        help="put the original textures back from the backup, byte for byte")
    parser.add_argument("--strength", type=number_in(float, 0.0, 1.0), default=1.0,
                        help="fraction of the cast removed (default 1), measured after clipping; a shift under "
                             "0.5 delta E is not written, so a low strength on a small cast writes nothing "
                             "(with a warning)")
    parser.add_argument("--otsu", action="store_true",
                        help="measure the cast only over texels brighter than OTSU's threshold of L")
    parser.add_argument("--erode", type=number_in(int, 0), default=1,
                        help="texels eroded off the UV coverage (default 1)")
    parser.add_argument("--backup-dir", help="backup folder (default: uw_recolour_backup/ beside the textures)")
    parser.add_argument("--picture", help="write a PNG with before/after swatches and a/b histograms")
    parser.add_argument("--jpeg-quality", type=JPEG_QUALITY, default=95,
                        help="quality for JPEG textures, 1..100 (default 95)")
    parser.add_argument("--dry-run", action="store_true", help="measure and report the cast; write nothing")
    parser.add_argument("--page-cache", type=number_in(int, 0), default=1024, metavar="MB",
                        help="decoded pages kept between the statistics and the correction pass "
                             "(default 1024; 0: strictly one page in memory at a time, each read twice)")


def _objects(bpy, names):
    from ..cli import CommandError
    if not names:
        found = [o for o in bpy.data.objects if o.type == "MESH" and o.get("uw_role") == "mesh"]
        if not found:
            raise CommandError("no --object given and no imported textured mesh (uw_role='mesh') in the file")
        return found
    missing = [n for n in names if n not in bpy.data.objects]
    if missing:
        raise CommandError(f"no object named {', '.join(map(repr, missing))} in the .blend")
    return [bpy.data.objects[n] for n in names]


def run(args, progress) -> dict:
    from ..blender.session import BlendFileError, open_blend, save_blend
    from ..blender.textures import recolour_objects, restore_objects
    from ..cli import CommandError
    from ..recolour.options import RecolourError, RecolourOptions

    if args.picture:
        output_file(args.picture, "--picture")
    if args.backup_dir and not args.restore:
        output_folder(args.backup_dir, "--backup-dir")
    try:
        bpy = open_blend(args.blend)
    except BlendFileError as error:
        raise CommandError(str(error)) from None
    objects = _objects(bpy, args.object)
    try:
        if args.restore:
            out = restore_objects(objects, progress, backup_dir=args.backup_dir)
        else:
            options = RecolourOptions(strength=args.strength, use_otsu=args.otsu, erode_px=args.erode,
                                      backup_dir=args.backup_dir, picture=args.picture,
                                      jpeg_quality=args.jpeg_quality, dry_run=args.dry_run,
                                      cache_bytes=max(args.page_cache, 0) << 20)
            result, gathered = recolour_objects(objects, options, progress)
            out = result.as_dict()
            if any(p.new_data is not None for p in gathered.pages) and not args.save:  # packed, changed
                out["warnings"].append("packed images were changed in memory only: use --save to keep them")
    except RecolourError as error:
        raise CommandError(str(error)) from None
    for warning in out["warnings"]:  # an interrupted run settled first, already neutral, packed images...
        logger.warning(warning)
    out["objects"] = [o.name for o in objects]
    for failed in out.get("failed", []):  # the exit status says 1: each reason on stderr, not only in --json
        logger.error(f"{failed['image']}: {failed['reason']}")
    if args.save and not args.dry_run:
        target = args.blend or bpy.data.filepath
        if not target:
            raise CommandError("--save needs --blend (or an open .blend file)")
        out["saved"] = str(save_blend(target))
    return out
