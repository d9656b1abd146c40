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
from . import number_in, output_file, output_folder

logger = get_logger(__name__)

HELP = "Import a COLMAP model or workspace into a .blend: cameras, point cloud, meshes"


def configure(parser):
    parser.add_argument("model", help="a COLMAP model folder (cameras/images/points3D .bin or .txt) "
                                      "or a workspace (sparse/0, dense/0/sparse, fused.ply, meshed-*.ply)")
    parser.add_argument("--blend", help="the .blend to write (added to when it exists); may be left out "
                                        "inside a Blender binary with a file open")
    parser.add_argument("--images", help="the photos' folder (default: found beside the model)")
    parser.add_argument("--no-photos", action="store_true", help="no background photos on the cameras")
    parser.add_argument("--no-points", action="store_true", help="leave out the sparse point cloud")
    parser.add_argument("--no-meshes", action="store_true", help="leave out fused.ply and meshed-*.ply")
    parser.add_argument("--sparse", action="store_true",
                        help="in a workspace, take sparse/0 even when the undistorted dense model is there")
    parser.add_argument("--undistort", metavar="DIR",
                        help="undistort a distorted model and its photos with pycolmap into DIR first, "
                             "then import the exact pinhole result")
    parser.add_argument("--animate", action="store_true",
                        help="add a camera that flies through the poses, one frame per photo")
    parser.add_argument("--point-radius", type=number_in(float, 0.0),
                        help="point display radius (default: from the scene size)")
    parser.add_argument("--name", help="collection name (default: the model or workspace folder name)")


def options_from_args(args) -> import_model.ImportOptions:
    return import_model.ImportOptions(
        path=args.model, images_dir=args.images, import_photos=not args.no_photos,
        import_points=not args.no_points, import_meshes=not args.no_meshes,
        prefer_undistorted=not args.sparse, undistort_dir=args.undistort, animate=args.animate,
        point_radius=args.point_radius, name=args.name)


def run(args, progress) -> dict:
    options = options_from_args(args)
    if args.blend:  # before the model is read: the .blend is written last
        output_file(args.blend, "--blend")
    if args.undistort:
        output_folder(args.undistort, "--undistort")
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
