"""Benchmark: real SfM through ``uw_addon.reconstruct`` with ``ReconstructOptions``' defaults
(the sparse quality ``DEFAULT_SPARSE_QUALITY``; no guided matching).

For ``sceaux_castle`` (11 photos, 2832x2128: all 11 must register) and
``underwater/multiview_subvo_pool`` (20 frames, 1280x720, sequential matcher) it
prints registered photos, 3D points before and after the reprojection filter,
RMS reprojection error before and after, every filter round and the time per
phase. ``--colmap-defaults`` also runs COLMAP's own defaults (3200 px, 8192
keypoints, no guided matching) on the same photos, for a comparison in one run.

    .venv/bin/python bench/bench_reconstruct.py [--only sceaux|pool] [--colmap-defaults]

Shared 2-core machine: each run takes minutes.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

import cv2  # noqa: E402,F401  (before anything can load pycolmap)

from uw_addon.deps import pycolmap  # noqa: E402
from uw_addon.progress import Progress, StderrReporter  # noqa: E402
from uw_addon.reconstruct.sfm import ReconstructOptions, run_reconstruct

DATASETS = ROOT.parent / "shared" / "datasets"
CASES = {
    "sceaux": (DATASETS / "sceaux_castle" / "images", dict(matcher="exhaustive"), 11),
    "pool": (DATASETS / "underwater" / "multiview_subvo_pool", dict(matcher="sequential"), None),
}
COLMAP_DEFAULTS = dict(max_image_size=3200, max_num_features=8192, max_num_matches=32768,
                       guided_matching=False)


def run(name, images, settings, expect_all, workdir: Path):
    workspace = workdir / name
    options = ReconstructOptions(**settings)
    result = run_reconstruct(images, workspace, options, Progress(StderrReporter(interval=5.0)))
    phases = "  ".join(f"{k} {v:.1f}s" for k, v in result.phase_seconds.items())
    print(f"{name}: {result.registered}/{result.images} photos registered"
          + (f" ({'all' if result.registered == expect_all else 'NOT all'} {expect_all} required)"
             if expect_all else ""))
    print(f"  points {result.points_before_filter} -> {result.points} after the filter; "
          f"RMS {result.rms_before:.3f} -> {result.rms_after:.3f} px; cameras {result.cameras}")
    for r in result.filter_rounds:
        print(f"  filter round {r['round']}: removed {r['removed']} of {r['points_before']} "
              f"(kept by guard {r['kept_by_guard']}), RMS {r['rms_before']:.3f} -> {r['rms_after']:.3f}")
    print(f"  time {result.seconds:.1f}s: {phases}")
    for warning in result.warnings:
        print(f"  warning: {warning}")
    sys.stdout.flush()
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=sorted(CASES))
    parser.add_argument("--colmap-defaults", action="store_true",
                        help="also run COLMAP's default extraction/matching settings")
    parser.add_argument("--keep", metavar="DIR", help="keep the workspaces in DIR")
    args = parser.parse_args()
    pycolmap().logging.minloglevel = 2
    workdir = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_reconstruct."))
    try:
        for name, (images, settings, expect_all) in CASES.items():
            if args.only and name != args.only:
                continue
            if not images.is_dir():
                print(f"{name}: {images} is not present; skipped")
                continue
            detail = run(name, images, settings, expect_all, workdir)
            if args.colmap_defaults:
                plain = run(f"{name}-colmap-defaults", images, {**settings, **COLMAP_DEFAULTS},
                            expect_all, workdir)
                print(f"  {name}: keep-detail / COLMAP defaults: points "
                      f"{detail.points / max(plain.points, 1):.2f}x, time "
                      f"{detail.seconds / max(plain.seconds, 1e-9):.2f}x")
    finally:
        if not args.keep:
            shutil.rmtree(workdir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
