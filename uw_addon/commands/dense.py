"""``python -m uw_addon dense WORKSPACE``: depth maps, fusion and the dense mesh of a workspace."""

from __future__ import annotations

from ..dense.stage import DenseError, DenseOptions, dense_workspace
from ..dense.stereo import PRESETS
from ..log import get_logger
from ..surface.meshing import MeshOptions
from . import number_in

logger = get_logger(__name__)

HELP = "depth maps per photo (CPU; COLMAP's PatchMatch with CUDA), fused by COLMAP, and their Poisson mesh"
QUALITIES = tuple(PRESETS)
MESH_DEPTH = number_in(int, 1, 16, "Poisson octree depth")


def configure(parser) -> None:
    parser.add_argument("workspace", help="a COLMAP workspace with an undistorted dense/ folder "
                                          "(reconstruct makes it), or the dense/ folder itself")
    add_dense_options(parser)
    parser.add_argument("--no-mesh", action="store_true", help="stop after fusion (no Poisson mesh)")
    parser.add_argument("--mesh-depth", type=MESH_DEPTH, default=MeshOptions().depth,
                        help="Poisson octree depth (2^depth cells across the scene; default %(default)s)")


def add_dense_options(parser, prefix: str = "") -> None:
    """The dense options, also offered by ``reconstruct --dense`` and ``pipeline`` (with a prefix)."""
    parser.add_argument(f"--{prefix}quality", dest="dense_quality", choices=QUALITIES, default="medium",
                        help="low: quarter-side images, fastest; medium (default): half the side, as "
                             "the Adams workflow; high: full resolution, about 3x medium's time")
    parser.add_argument(f"--{prefix}jobs", dest="dense_jobs", type=number_in(int, 0), default=0, metavar="N",
                        help="worker processes for the depth maps (default: up to 2)")


def options_from_args(args) -> DenseOptions:
    return DenseOptions(quality=args.dense_quality, jobs=args.dense_jobs)


def run_on(workspace, args, progress, mesh_depth=None) -> dict:
    from ..cli import CommandError
    mesh = False if getattr(args, "no_mesh", False) else MeshOptions(depth=mesh_depth or MeshOptions().depth)
    try:
        result = dense_workspace(workspace, options_from_args(args), mesh, progress)
    except DenseError as error:
        raise CommandError(str(error)) from None
    for skipped in result["skipped"]:
        logger.warning(f"{skipped['image']}: no depth map ({skipped['reason']})")
    return result


def run(args, progress) -> dict:
    return run_on(args.workspace, args, progress, args.mesh_depth)
