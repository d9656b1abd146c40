"""``python -m uw_addon import MODEL_OR_WORKSPACE --blend OUT.blend [--json]``

Reads a COLMAP model (or finds it in a workspace) and writes a .blend with the
cameras, the point cloud and the meshes in one collection. When OUT.blend exists,
the collection is added to it (like an import in Blender); otherwise it is created.
"""

from __future__ import annotations

from pathlib import Path

from .. import import_model
from ..blender import import_scene, session
from ..cli import CommandError
from ..log import get_logger
from ..options import add_arguments, from_args
from . import output_file, output_folder

logger = get_logger(__name__)

HELP = "Import a COLMAP model or workspace into a .blend: cameras, point cloud, meshes"


def configure(parser):
    parser.add_argument("model", help="a COLMAP model folder (cameras/images/points3D .bin or .txt) "
                                      "or a workspace (sparse/0, dense/0/sparse, fused.ply, meshed-*.ply)")
    parser.add_argument("--blend", help="the .blend to write (added to when it exists); may be left out "
                                        "inside a Blender binary with a file open")
    add_arguments(parser, import_model.ImportOptions)


def options_from_args(args) -> import_model.ImportOptions:
    return from_args(import_model.ImportOptions, args, base=import_model.ImportOptions(path=args.model))


def run(args, progress) -> dict:
    options = options_from_args(args)
    if args.blend:  # before the model is read: the .blend is written last
        output_file(args.blend, "--blend")
    if options.undistort_dir:
        output_folder(options.undistort_dir, "--undistort")
    try:  # the whole model is read and checked before Blender is touched
        plan = import_model.load(options, progress.sub(0.0, 0.7))
    except import_model.ModelImportError as error:
        raise CommandError(str(error)) from error
    progress.update(0.75, "building the Blender scene")
    try:
        if not args.blend and not session.open_file_path():
            raise CommandError("no .blend to import into: give --blend OUT.blend")
        if args.blend and Path(args.blend).is_file():
            bpy = session.open_blend(args.blend)
        elif args.blend:
            bpy = session.new_blend()
        else:
            bpy = session.open_blend(None)
        result = import_scene.build(plan, options, bpy.context.scene)
        progress.update(0.9, "saving")
        saved = session.save_blend(args.blend or bpy.data.filepath)
    except session.BlendFileError as error:
        raise CommandError(str(error)) from error
    progress.update(1.0, "imported")
    result.update({"blend": str(saved), "model": plan.model_dir, "source": plan.source})
    for warning in result["warnings"]:
        logger.warning(warning)
    return result
