"""``python -m uw_addon surface WORKSPACE``: the surface stage on a workspace: the Poisson mesh of
its fused (or sparse) points, trimmed, unwrapped and textured from its photos."""

from __future__ import annotations

import dataclasses

from ..cli import CommandError
from ..options import add_arguments, from_args
from ..surface.build import SurfaceError, SurfaceOptions, run_surface
from ..surface.meshing import MeshOptions
from ..surface.texture import TextureOptions
from ..trim.cocoon import TrimOptions

HELP = "Mesh a workspace's points (Poisson), trim the cocoon and texture the mesh from the photos"


def configure(parser) -> None:
    parser.add_argument("workspace", help="a COLMAP workspace (reconstruct, and dense for the real shape)")
    parser.add_argument("--images", metavar="DIR", help="the photos, where the workspace has no undistorted ones")
    parser.add_argument("--no-trim", action="store_true", help="keep the extrapolated cocoon")
    parser.add_argument("--sparse", action="store_true", help="mesh the sparse points even when there are fused ones")
    add_arguments(parser, SurfaceOptions)
    add_arguments(parser.add_argument_group("mesh"), MeshOptions, dest_prefix="mesh.")
    add_arguments(parser.add_argument_group("texture"), TextureOptions, dest_prefix="texture.")
    add_arguments(parser.add_argument_group("trim"), TrimOptions, dest_prefix="trim.")


def options_from_args(args) -> SurfaceOptions:
    options = from_args(SurfaceOptions, args)
    return dataclasses.replace(
        options, use_dense=not args.sparse, mesh=from_args(MeshOptions, args, dest_prefix="mesh."),
        texture=from_args(TextureOptions, args, dest_prefix="texture."),
        trim=None if args.no_trim else from_args(TrimOptions, args, dest_prefix="trim."))


def run(args, progress) -> dict:
    try:
        return run_surface(args.workspace, options_from_args(args), progress, images_dir=args.images)
    except SurfaceError as error:
        raise CommandError(str(error)) from None
