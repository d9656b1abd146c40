"""Benchmark: what Adams enhancement gains on real underwater photos.

For the original photos, CLAHE 16x16 / clip 1.0 (the paper's recommendation) and
8x8 / 2.0 (the comparison in its section 4.2), it prints:
- SIFT keypoints per image on ``underwater/single`` and ``multiview_subvo_pool``;
- RANSAC-verified matches per neighbouring pair of ``multiview_subvo_pool``
  (the figure that matters: raw keypoints reward amplified noise);
- UCIQE and UIQM means (this project's implementation; see uw_addon/quality.py);
- the SfM outcome of the pool sequence (registered images, 3D points) through
  ``uw_addon.reconstruct`` when it exists, else "SfM: not available yet".

    .venv/bin/python bench/bench_enhance.py [--no-sfm] [--frames 20]

Shared 2-core machine: the SfM runs take minutes each.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("GLOG_minloglevel", "2")  # COLMAP's per-image log lines drown the figures

import cv2  # noqa: E402,F401  (before anything can load pycolmap)

from uw_addon.enhance.options import EnhanceOptions
from uw_addon.enhance.batch import run_enhance
from uw_addon.enhance.features import EvalOptions, evaluate

DATASETS = ROOT.parent / "shared" / "datasets" / "underwater"
VARIANTS = (("16x16/1.0", 16, 1.0), ("8x8/2.0", 8, 2.0))


# Lighter than the stage's defaults (32k features, exhaustive guided matching took hours
# on this shared machine): the sequence is a video, so each frame is matched with its
# neighbours only. The comparison between variants is what counts.
SFM_SETTINGS = dict(matcher="sequential", sequential_overlap=10, max_num_features=8192,
                    guided_matching=False, undistort=False)


def sfm(images: Path, workspace: Path):
    try:
        from uw_addon.reconstruct.sfm import ReconstructOptions, run_reconstruct
    except ImportError:
        return None
    result = run_reconstruct(images, workspace, ReconstructOptions(**SFM_SETTINGS))
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-sfm", action="store_true")
    parser.add_argument("--frames", type=int, default=20)
    args = parser.parse_args()
    if not DATASETS.is_dir():
        print(f"{DATASETS} is not present")
        return
    work = Path(tempfile.mkdtemp(prefix="uw_bench_enhance_"))
    try:
        pool = work / "pool"
        pool.mkdir()
        for frame in sorted((DATASETS / "multiview_subvo_pool").glob("*.jpg"))[:args.frames]:
            shutil.copy(frame, pool / frame.name)
        rows = {}
        for label, tile, clip in VARIANTS:
            for name, folder in (("single", DATASETS / "single"), ("pool", pool)):
                out = work / f"{name}_{tile}_{clip}"
                result = run_enhance([folder], out, EnhanceOptions(tile=tile, clip_limit=clip, jobs=2))
                assert not result.failed, result.failed
                started = time.perf_counter()
                figures = evaluate(folder, out, EvalOptions(pairs="neighbours" if name == "pool" else "none"))
                rows[(name, label)] = (figures.totals, out, time.perf_counter() - started)
                rows[(name, "original")] = (figures.totals, folder, 0.0)  # the orig_* fields
        print("SIFT keypoints per image (mean), verified matches per neighbouring pool pair (mean / min),")
        print("UCIQE and UIQM means; shared 2-core machine")
        print(f"{'set':7} {'variant':10} {'keypoints':>10} {'verified':>9} {'min':>6} {'UCIQE':>7} {'UIQM':>6}")
        for name in ("single", "pool"):
            for label in ("original",) + tuple(v[0] for v in VARIANTS):
                totals = rows[(name, label)][0]
                key = "orig" if label == "original" else "enh"
                verified = totals.get(f"mean_verified_{key}")
                print(f"{name:7} {label:10} {totals[f'mean_keypoints_{key}']:10.0f} "
                      f"{verified if verified is not None else '-':>9} {totals.get(f'min_verified_{key}', '-'):>6} "
                      f"{totals[f'mean_uciqe_{key}']:7.3f} {totals[f'mean_uiqm_{key}']:6.2f}")
        for label in tuple(v[0] for v in VARIANTS):
            totals = rows[("pool", label)][0]
            print(f"pool {label}: verified ratio to original {totals.get('verified_ratio')}, "
                  f"keypoint ratio {totals.get('keypoint_ratio')}")
        if args.no_sfm:
            return
        settings = ", ".join(f"{k}={v}" for k, v in SFM_SETTINGS.items())
        print(f"SfM of the pool sequence, {args.frames} frames of 1280x720 "
              f"(uw_addon.reconstruct: {settings}; SIMPLE_RADIAL, one camera, incremental mapper, "
              "native resolution, the stage's 2 px filter):", flush=True)
        print(f"  {'variant':10} {'registered':>10} {'3D points':>10} {'RMS px':>7} {'seconds':>8}")
        for label in ("original",) + tuple(v[0] for v in VARIANTS):
            started = time.perf_counter()
            outcome = sfm(rows[("pool", label)][1], work / f"sfm_{label.replace('/', '_')}")
            if outcome is None:
                print("SfM: not available yet")
                break
            print(f"  {label:10} {f'{outcome.registered}/{outcome.images}':>10} {outcome.points:10d} "
                  f"{outcome.rms_after:7.3f} {time.perf_counter() - started:8.0f}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
