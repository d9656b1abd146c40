"""``python -m uw_addon trim --blend IN.blend --object MESH [--points CLOUD] [--out OUT.blend]``

The CLI face of :func:`uw_addon.blender_trim.trim_object` (the same code the
Blender operators run). The input .blend is never modified: the trimmed scene
goes to ``--out``; without it nothing is saved and only the figures are printed.
"""

from __future__ import annotations

from ..blender import session as blender_session
from ..blender import trim as blender_trim
from ..cli import CommandError
from ..log import get_logger
from ..trim import TrimOptions
from ..options import add_arguments, from_args
from . import output_file

logger = get_logger(__name__)

HELP = "Find and remove the extrapolated cocoon around a reconstructed mesh"


def configure(parser) -> None:
    parser.add_argument("--blend", metavar="IN.blend",
                        help="scene to read (inside a Blender binary: the open file if left out)")
    parser.add_argument("--object", required=True, metavar="MESH", help="name of the mesh object to trim")
    parser.add_argument("--points", metavar="POINTS_OBJECT",
                        help="point cloud object (default: the reconstruction's own, a fused one first)")
    parser.add_argument("--cameras", metavar="COLLECTION",
                        help="collection of the cameras that saw the mesh (default: the reconstruction's own)")
    parser.add_argument("--out", metavar="OUT.blend",
                        help="where to save the trimmed scene (default: save nothing, print the figures)")
    add_arguments(parser, TrimOptions)


def options_from_args(args) -> TrimOptions:
    return from_args(TrimOptions, args)


def run(args, progress) -> dict:
    if args.out:  # before the work: the trimmed scene is saved last
        output_file(args.out, "--out")
    try:
        bpy = blender_session.open_blend(args.blend)
    except blender_session.BlendFileError as error:
        raise CommandError(str(error)) from error
    obj = bpy.data.objects.get(args.object)
    if obj is None:
        raise CommandError(f"{args.blend or 'the open file'}: no object named '{args.object}'")
    points = None
    if args.points:
        points = bpy.data.objects.get(args.points)
        if points is None:
            raise CommandError(f"{args.blend or 'the open file'}: no object named '{args.points}'")
    cameras = None
    if args.cameras:
        collection = bpy.data.collections.get(args.cameras)
        if collection is None:
            raise CommandError(f"{args.blend or 'the open file'}: no collection named '{args.cameras}'")
        cameras = list(collection.all_objects)
    try:
        summary = blender_trim.trim_object(obj, points, options_from_args(args), progress.sub(0, 0.9),
                                           camera_objects=cameras)
    except blender_trim.TrimSceneError as error:
        raise CommandError(str(error)) from error
    for warning in summary["warnings"]:
        logger.warning(warning)
    if args.out:
        progress.update(0.95, "saving")
        summary["out"] = str(blender_session.save_blend(args.out))
    else:
        summary["out"] = None
    progress.update(1.0, f"{summary['faces_removed']} of {summary['faces_before']} faces removed")
    return summary
