"""``python -m uw_addon eval-features ORIG_DIR ENH_DIR``: what an enhancement gains."""

from __future__ import annotations

import sys
from pathlib import Path

from ..cli import CommandError
from ..enhance.features import EvalOptions, evaluate, table
from ..options import add_arguments, from_args

HELP = "Count SIFT keypoints and RANSAC-verified matches, original against enhanced"


def configure(parser):
    parser.add_argument("original", metavar="ORIG_DIR")
    parser.add_argument("enhanced", metavar="ENH_DIR")
    add_arguments(parser, EvalOptions)


def run(args, progress):
    for folder in (args.original, args.enhanced):
        if not Path(folder).is_dir():
            raise CommandError(f"{folder}: not a folder")
    options = from_args(EvalOptions, args)
    result = evaluate(args.original, args.enhanced, options, progress)
    if not result.images:
        raise CommandError(f"no image of {args.original} has a counterpart in {args.enhanced}")
    if not args.json:
        print(table(result))
    else:
        print(table(result), file=sys.stderr)
    return result.as_dict()
