"""``python -m uw_addon reconstruct IMAGES --workspace DIR ...``

The CLI face of :func:`uw_addon.reconstruct.run_reconstruct`. The Blender operator
builds its child-process command line with :func:`to_argv`, and this module
parses it back with :func:`options_from_args`, so both share one options object.
"""

from __future__ import annotations

import dataclasses
import sys

from ..cli import CommandError
from ..dense.stage import DenseOptions
from ..log import get_logger
from ..options import add_arguments, from_args, to_argv as options_argv
from ..reconstruct.reproj_filter import FilterOptions
from ..reconstruct.sfm import (DEFAULT_SPARSE_QUALITY, SPARSE_QUALITIES, ReconstructError, ReconstructOptions,
                               run_reconstruct)
from . import output_folder
from .dense import SHARED as SHARED_DENSE, add_dense_options
from .dense import run_on as run_dense_on

logger = get_logger(__name__)

HELP = "Reconstruct photos into a COLMAP workspace (pycolmap), with the iterative reprojection filter"

# Their defaults come from --sparse-quality unless given.
QUALITY_KEYS = ("max_image_size", "max_num_features", "max_num_matches")


def configure(parser) -> None:
    parser.add_argument("images", metavar="IMAGES", help="folder of photos (sub-folders included)")
    parser.add_argument("--workspace", required=True, metavar="DIR",
                        help="COLMAP workspace to write: database.db, sparse/0, dense/")
    add_arguments(parser, ReconstructOptions, defaults={key: None for key in QUALITY_KEYS})
    add_sparse_quality(parser)
    add_arguments(parser, FilterOptions, dest_prefix="filter.")
    parser.add_argument("--dense", action="store_true",
                        help="then the dense stage: depth maps, fusion and the dense mesh (see 'dense --help')")
    add_dense_options(parser, prefix="dense-", names=SHARED_DENSE)


def add_sparse_quality(parser, default=DEFAULT_SPARSE_QUALITY) -> None:
    """``--sparse-quality``, also offered by ``pipeline``."""
    described = "; ".join(f"{name}: {q['max_num_features']} keypoints at "
                          f"{'native size' if not q['max_image_size'] else str(q['max_image_size']) + ' px'}"
                          for name, q in SPARSE_QUALITIES.items())
    parser.add_argument("--sparse-quality", choices=tuple(SPARSE_QUALITIES), default=default,
                        help=f"what SIFT sees and keeps ({described}; default {DEFAULT_SPARSE_QUALITY})")


def sparse_quality_settings(quality: str) -> dict:
    """The [reconstruct] keys a sparse quality sets."""
    return {key: SPARSE_QUALITIES[quality][key] for key in QUALITY_KEYS}


def options_from_args(args) -> ReconstructOptions:
    options = from_args(ReconstructOptions, args, base=ReconstructOptions.for_quality(args.sparse_quality))
    return dataclasses.replace(options, filter=from_args(FilterOptions, args, dest_prefix="filter."))


def to_argv(images, workspace, options: ReconstructOptions) -> list:
    """The ``reconstruct`` command line for these options (for a child process)."""
    return ["reconstruct", str(images), "--workspace", str(workspace), *options_argv(options),
            *options_argv(options.filter)]


def dense_argv(quality: str, jobs: int = 0) -> list:
    """``reconstruct``'s extra arguments that run the dense stage after it (for a child process)."""
    return ["--dense", *options_argv(DenseOptions(quality=quality, jobs=int(jobs)), SHARED_DENSE,
                                     flags={name: f"--dense-{name}" for name in SHARED_DENSE})]


def run(args, progress) -> dict:
    if args.dense and not args.undistort:
        raise CommandError("--dense needs the undistorted dense/ folder: leave out --no-undistort")
    output_folder(args.workspace, "--workspace")
    try:
        result = run_reconstruct(args.images, args.workspace, options_from_args(args),
                             progress.sub(0.0, 0.6) if args.dense else progress)
    except ReconstructError as error:
        # Enhancing is a stage of its own here (the pipeline runs it first).
        hint = "; enhanced photos may match better (uw_addon enhance)" if error.reason == "matches" else ""
        raise CommandError(f"{error}{hint}") from None
    for line in result.warnings:
        logger.warning(line)
    if not args.quiet:  # the outcome, in a line a person reads (the figures are in --json)
        for r in result.filter_rounds:
            print(f"filter round {r['round']}: removed {r['removed']} of {r['points_before']} points "
                  f"({r['kept_by_guard']} kept to protect sparse photos), RMS "
                  f"{r['rms_before']:.3f} -> {r['rms_after']:.3f} px", file=sys.stderr)
        print(f"{result.registered}/{result.images} photos registered, {result.points} points, "
              f"RMS {result.rms_before:.3f} -> {result.rms_after:.3f} px, model in {result.model_path}",
              file=sys.stderr)
    figures = result.as_dict()
    figures["failed"] = result.skipped  # unreadable photos: the run went on without them
    if args.dense:
        figures["dense"] = run_dense_on(args.workspace, args, progress.sub(0.6, 1.0))
    return figures
