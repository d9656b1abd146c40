"""``python -m uw_addon eval-features ORIG_DIR ENH_DIR``: what an enhancement gains."""

from __future__ import annotations

import sys
from pathlib import Path

from ..cli import CommandError
from ..enhance.features import EvalOptions, evaluate, table

HELP = "Count SIFT keypoints and RANSAC-verified matches, original against enhanced"


def configure(parser):
    d = EvalOptions()
    parser.add_argument("original", metavar="ORIG_DIR")
    parser.add_argument("enhanced", metavar="ENH_DIR")
    parser.add_argument("--pairs", choices=("neighbours", "all", "none"), default=d.pairs,
                        help="which image pairs to match: neighbours in name order (default) or all")
    parser.add_argument("--max-size", type=int, default=d.max_size, help="long side SIFT runs at (1600)")
    parser.add_argument("--ransac-px", type=float, default=d.ransac_px,
                        help="RANSAC threshold of the fundamental matrix, pixels (4)")
    parser.add_argument("--no-quality", action="store_true", help="skip UCIQE and UIQM")


def run(args, progress):
    for folder in (args.original, args.enhanced):
        if not Path(folder).is_dir():
            raise CommandError(f"{folder}: not a folder")
    options = EvalOptions(pairs=args.pairs, max_size=args.max_size, ransac_px=args.ransac_px,
                          quality=not args.no_quality)
    result = evaluate(args.original, args.enhanced, options, progress)
    if not result.images:
        raise CommandError(f"no image of {args.original} has a counterpart in {args.enhanced}")
    if not args.json:
        print(table(result))
    else:
        print(table(result), file=sys.stderr)
    return result.as_dict()
