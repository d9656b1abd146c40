"""``python -m uw_addon reconstruct IMAGES --workspace DIR ...``

The CLI face of :func:`uw_addon.reconstruct.reconstruct`. The Blender operator
builds its child-process command line with :func:`to_argv`, and this module
parses it back with :func:`options_from_args`, so both share one options object.
"""

from __future__ import annotations

import argparse

from ..log import get_logger
from ..reconstruct.reproj_filter import FilterOptions
from ..reconstruct.sfm import (CAMERA_SHARING, DEFAULT_SPARSE_QUALITY, MAPPERS, MATCHERS, SPARSE_QUALITIES,
                               ReconstructError, ReconstructOptions, reconstruct)
from . import number_in, output_folder
from .dense import add_dense_options
from .dense import run_on as run_dense_on

logger = get_logger(__name__)

HELP = "Reconstruct photos into a COLMAP workspace (pycolmap), with the iterative reprojection filter"

_D = ReconstructOptions()
_F = FilterOptions()


def configure(parser) -> None:
    parser.add_argument("images", metavar="IMAGES", help="folder of photos (sub-folders included)")
    parser.add_argument("--workspace", required=True, metavar="DIR",
                        help="COLMAP workspace to write: database.db, sparse/0, dense/")
    parser.add_argument("--matcher", choices=MATCHERS, default=_D.matcher,
                        help=f"photo pairs to match (default {_D.matcher}; sequential for "
                             f"video-like surveys; spatial needs GPS in the EXIF)")
    parser.add_argument("--sequential-overlap", type=number_in(int, 1), default=_D.sequential_overlap, metavar="N",
                        help=f"sequential matcher: neighbours per photo (default {_D.sequential_overlap})")
    parser.add_argument("--mapper", choices=MAPPERS, default=_D.mapper,
                        help=f"incremental or COLMAP's global mapper (default {_D.mapper})")
    parser.add_argument("--camera-model", default=_D.camera_model, metavar="MODEL",
                        help=f"COLMAP camera model (default {_D.camera_model}; e.g. OPENCV, RADIAL, PINHOLE)")
    parser.add_argument("--camera-sharing", choices=CAMERA_SHARING, default=_D.camera_sharing,
                        help=f"one camera for all photos, per folder, or per photo (default "
                             f"{_D.camera_sharing}); photos of different sizes never share one")
    add_sparse_quality(parser)
    parser.add_argument("--max-image-size", type=number_in(int, 0), default=None, metavar="PX",
                        help="longest side SIFT sees; 0 = native resolution (default: the sparse quality's)")
    parser.add_argument("--max-features", type=number_in(int, 1), default=None, metavar="N",
                        help="SIFT keypoints per photo (default: the sparse quality's)")
    parser.add_argument("--max-matches", type=number_in(int, 1), default=None, metavar="N",
                        help="matches per photo pair (default: the sparse quality's)")
    parser.add_argument("--guided-matching", action=argparse.BooleanOptionalAction,
                        default=_D.guided_matching,
                        help="re-match guided by the two-view geometry (default off: on the "
                             "CPU it costs about 20x the time and GBs of memory per pair "
                             "at high keypoint counts)")
    parser.add_argument("--max-reproj-error", type=number_in(float, 0.0), default=_F.max_error, metavar="PX",
                        help=f"filter: delete points whose RMS reprojection error exceeds this "
                             f"(default {_F.max_error}); 0 turns the filter off")
    parser.add_argument("--filter-rounds", type=number_in(int, 0), default=_F.max_rounds, metavar="N",
                        help=f"filter: at most N delete-then-bundle-adjust rounds (default {_F.max_rounds})")
    parser.add_argument("--filter-min-fraction", type=number_in(float, 0.0, 1.0), default=_F.min_removed_fraction,
                        metavar="F", help=f"filter: stop when a round removes less than this "
                                          f"fraction of the points (default {_F.min_removed_fraction})")
    parser.add_argument("--min-observations", type=number_in(int, 0), default=_F.min_observations_per_image,
                        metavar="N", help=f"filter: keep at least N observations in every photo "
                                          f"(default {_F.min_observations_per_image})")
    parser.add_argument("--no-undistort", dest="undistort", action="store_false",
                        help="do not write the undistorted dense/ workspace")
    parser.add_argument("--threads", type=int, default=_D.num_threads, metavar="N",
                        help="threads for COLMAP (default -1: all cores)")
    parser.add_argument("--dense", action="store_true",
                        help="then the dense stage: depth maps, fusion and the dense mesh (see 'dense --help')")
    add_dense_options(parser, prefix="dense-")


def add_sparse_quality(parser) -> None:
    """``--sparse-quality``, also offered by ``pipeline``."""
    described = "; ".join(f"{name}: {q['max_num_features']} keypoints at "
                          f"{'native size' if not q['max_image_size'] else str(q['max_image_size']) + ' px'}"
                          for name, q in SPARSE_QUALITIES.items())
    parser.add_argument("--sparse-quality", choices=tuple(SPARSE_QUALITIES), default=DEFAULT_SPARSE_QUALITY,
                        help=f"what SIFT sees and keeps ({described}; default %(default)s)")


def options_from_args(args) -> ReconstructOptions:
    given = {key: value for key, value in (("max_image_size", args.max_image_size),
                                           ("max_num_features", args.max_features),
                                           ("max_num_matches", args.max_matches)) if value is not None}
    return ReconstructOptions.for_quality(
        args.sparse_quality, **given,
        camera_model=args.camera_model, camera_sharing=args.camera_sharing,
        guided_matching=args.guided_matching,
        matcher=args.matcher, sequential_overlap=args.sequential_overlap, mapper=args.mapper,
        filter=FilterOptions(max_error=args.max_reproj_error, max_rounds=args.filter_rounds,
                             min_removed_fraction=args.filter_min_fraction,
                             min_observations_per_image=args.min_observations),
        undistort=args.undistort, num_threads=args.threads)


def to_argv(images, workspace, options: ReconstructOptions) -> list:
    """The ``reconstruct`` command line for these options (for a child process)."""
    f = options.filter
    argv = ["reconstruct", str(images), "--workspace", str(workspace),
            "--matcher", options.matcher, "--sequential-overlap", str(options.sequential_overlap),
            "--mapper", options.mapper, "--camera-model", options.camera_model,
            "--camera-sharing", options.camera_sharing,
            "--max-image-size", str(options.max_image_size),
            "--max-features", str(options.max_num_features),
            "--max-matches", str(options.max_num_matches),
            "--max-reproj-error", repr(float(f.max_error)), "--filter-rounds", str(f.max_rounds),
            "--filter-min-fraction", repr(float(f.min_removed_fraction)),
            "--min-observations", str(f.min_observations_per_image),
            "--threads", str(options.num_threads)]
    argv.append("--guided-matching" if options.guided_matching else "--no-guided-matching")
    if not options.undistort:
        argv.append("--no-undistort")
    return argv


def dense_argv(quality: str, jobs: int = 0) -> list:
    """``reconstruct``'s extra arguments that run the dense stage after it (for a child process)."""
    return ["--dense", "--dense-quality", quality, "--dense-jobs", str(int(jobs))]


def run(args, progress) -> dict:
    import sys

    from ..cli import CommandError
    if args.dense and not args.undistort:
        raise CommandError("--dense needs the undistorted dense/ folder: leave out --no-undistort")
    output_folder(args.workspace, "--workspace")
    try:
        result = reconstruct(args.images, args.workspace, options_from_args(args),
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
