"""``python -m uw_addon dense WORKSPACE``: depth maps, fusion and the dense mesh of a workspace."""

from __future__ import annotations

from ..cli import CommandError
from ..dense.stage import DenseError, DenseOptions, dense_workspace
from ..log import get_logger
from ..executor import ClusterError, ClusterOptions
from ..options import add_arguments, declared, from_args
from ..surface.meshing import MeshOptions

logger = get_logger(__name__)

HELP = "depth maps per photo (CPU; COLMAP's PatchMatch with CUDA), fused by COLMAP, and their Poisson mesh"


def configure(parser) -> None:
    parser.add_argument("workspace", help="a COLMAP workspace with an undistorted dense/ folder "
                                          "(reconstruct makes it), or the dense/ folder itself")
    add_dense_options(parser)
    parser.add_argument("--no-mesh", action="store_true", help="stop after fusion (no Poisson mesh)")
    add_arguments(parser, MeshOptions, ("depth",), dest_prefix="mesh_")
    add_arguments(parser, ClusterOptions, dest_prefix="cluster_")


# What ``reconstruct --dense`` and ``pipeline`` offer of the dense options (with a prefix).
SHARED = ("quality", "jobs")


def add_dense_options(parser, prefix: str = "", names=None) -> None:
    """The dense options as ``--PREFIXname``, their values in ``args.dense_<name>``."""
    names = names or tuple(d.name for d in declared(DenseOptions))
    add_arguments(parser, DenseOptions, names, dest_prefix="dense_",
                  flags={name: f"--{prefix}{name.replace('_', '-')}" for name in names})


def options_from_args(args) -> DenseOptions:
    return from_args(DenseOptions, args, dest_prefix="dense_")


def run_on(workspace, args, progress) -> dict:
    mesh = False if getattr(args, "no_mesh", False) else from_args(MeshOptions, args, dest_prefix="mesh_")
    cluster = from_args(ClusterOptions, args, dest_prefix="cluster_")
    try:
        result = dense_workspace(workspace, options_from_args(args), mesh, progress, cluster.address)
    except (DenseError, ClusterError) as error:
        raise CommandError(str(error)) from None
    for skipped in result["skipped"]:
        logger.warning(f"{skipped['image']}: no depth map ({skipped['reason']})")
    return result


def run(args, progress) -> dict:
    return run_on(args.workspace, args, progress)
