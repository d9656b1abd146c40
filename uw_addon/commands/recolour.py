"""``python -m uw_addon recolour``: global grey world over an object's texture images, in place."""

from __future__ import annotations

from ..blender.session import BlendFileError, open_blend, save_blend
from ..blender.textures import recolour_objects, restore_objects
from ..cli import CommandError
from ..log import get_logger
from ..options import add_arguments, from_args
from ..recolour.options import RecolourError, RecolourOptions
from . import output_file, output_folder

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
    add_arguments(parser, RecolourOptions)


def _objects(bpy, names):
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
            options = from_args(RecolourOptions, args)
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
