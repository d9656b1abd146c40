"""``python -m uw_addon pipeline [IMAGES] [--out DIR] ...``: the whole chain."""

from __future__ import annotations

from pathlib import Path

from ..log import get_logger
from .dense import add_dense_options
from .reconstruct import add_sparse_quality
from .dense import options_from_args as dense_options_from_args

logger = get_logger(__name__)

HELP = ("Run the whole chain: enhance, reconstruct, dense, mesh, trim and texture, import, recolour; "
        "save .blend and .glb (no IMAGES: the underwater sample in samples/pool)")


def configure(parser) -> None:
    parser.add_argument("images", nargs="?", help="folder of survey photos (default: the shipped sample)")
    parser.add_argument("--out", help="output folder (default: out/sample for the sample, else IMAGES/../uw_out)")
    parser.add_argument("--no-enhance", action="store_true", help="reconstruct from the original photos")
    parser.add_argument("--no-dense", action="store_true",
                        help="mesh the sparse points instead of dense depth maps (fast, but without the real shape)")
    add_dense_options(parser, prefix="dense-")
    parser.add_argument("--no-trim", action="store_true", help="keep the extrapolated cocoon")
    parser.add_argument("--no-recolour", action="store_true", help="leave the textures' colours alone")
    parser.add_argument("--no-glb", action="store_true", help="save the .blend only")
    parser.add_argument("--no-blender", action="store_true",
                        help="stop after the textured mesh (no .blend, .glb or recolouring; needs no bpy)")
    parser.add_argument("--mesh-depth", type=int, default=9, help="Poisson octree depth (default 9)")
    parser.add_argument("--page-size", type=int, default=4096, help="texture page size in texels (default 4096)")
    parser.add_argument("--pages", type=int, default=4, help="texture pages to fill, about (default 4)")
    parser.add_argument("--matcher", choices=("exhaustive", "sequential", "spatial"), default="exhaustive")
    add_sparse_quality(parser)


def run(args, progress) -> dict:
    from ..cli import CommandError
    from ..pipeline import SAMPLE_IMAGES, PipelineError, PipelineOptions, run_pipeline
    from ..reconstruct.sfm import ReconstructOptions

    if args.images:
        images = Path(args.images)
        out = Path(args.out) if args.out else images.resolve().parent / "uw_out"
    else:
        images = SAMPLE_IMAGES
        if not images.is_dir():
            raise CommandError(f"{images}: the sample is not here (it ships with the repository, "
                               "not the extension); give a folder of photos")
        out = Path(args.out) if args.out else Path.cwd() / "out" / "sample"
        logger.info(f"running on the shipped sample {images} into {out}")
    if not images.is_dir():
        raise CommandError(f"{images}: no such folder of photos")
    options = PipelineOptions(enhance=not args.no_enhance, trim=not args.no_trim,
                              dense=not args.no_dense, dense_options=dense_options_from_args(args),
                              recolour=not args.no_recolour, export_glb=not args.no_glb, blender=not args.no_blender,
                              mesh_depth=args.mesh_depth, page_size=args.page_size, max_pages=args.pages,
                              reconstruct_options=ReconstructOptions.for_quality(args.sparse_quality,
                                                                                  matcher=args.matcher))
    try:
        summary = run_pipeline(images, out, options, progress)
    except PipelineError as error:
        raise CommandError(str(error)) from None
    for failure in summary["steps"].get("enhance", {}).get("failed", []):  # the chain went on without them
        logger.warning(f"not enhanced, left out: {failure['error']}")
    return summary
