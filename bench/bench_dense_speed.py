"""Benchmark: CPU multi-view stereo, speed and accuracy per quality preset.

Two workloads:

* synthetic: the analytic ball-on-ground scene of tests/synthetic/ball_scene.py (6
  views, 640x480, exact depth): run_dense end to end (2 workers), then per map the
  median relative depth error where the map has a value, and the share of the
  ball's pixels filled, for the raw ("photometric") and checked ("geometric") maps.
  Fill is given over all views and over the inner 4 views (the end views see parts
  of the ball that only one neighbour confirms).
* real: the 5-photo COLMAP dense workspace in ../shared/datasets/marychrisgo_...
  (3.2 MP photos), copied to a temporary folder; speed, fill and fused points (no
  ground truth).

Seconds per megapixel are of the ORIGINAL photos: wall time of run_dense over the
photos' total pixels. CPU seconds (this process and its workers) are printed as
well, because the 2-core machine is shared and wall times move from run to run.

Anchor: ``pyarchinit-photogrammetry-core==0.5.0`` (``bench/requirements.txt``; or installed in
a folder named by ``PYTHONPATH``) runs its ``patchmatch_depth`` on the synthetic middle view at
the medium map size, beside our plane sweep on the same view. Growth: the medium run on
10 and 40 photos (``--growth``), seconds per photo and the ratio.

    .venv/bin/python bench/bench_dense_speed.py [--quality low,medium,high] [--real]
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

import cv2  # noqa: E402,F401  (before pycolmap)
import numpy as np  # noqa: E402

REAL = ROOT.parent / "shared" / "datasets" / "marychrisgo_colmap_dense_poisson" / "dense" / "0"


def cpu_seconds():
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def timed_run(dense, quality, jobs):
    from uw_addon.dense.stage import DenseOptions, run_dense
    cpu0, t0 = cpu_seconds(), time.perf_counter()
    result = run_dense(dense, DenseOptions(quality=quality, jobs=jobs))
    return result, time.perf_counter() - t0, cpu_seconds() - cpu0


def synthetic(quality, jobs, work):
    from tests.synthetic import ball_scene as T
    from uw_addon.dense import maps, stereo
    dense = work / f"synthetic_{quality}"
    K, poses, names = T.make_scene(dense)
    result, wall, cpu = timed_run(dense, quality, jobs)
    mp = len(names) * T.W * T.H / 1e6
    row = {"workload": "synthetic", "quality": quality, "photos": len(names), "megapixels": round(mp, 2),
           "seconds": round(wall, 2), "s_per_mp": round(wall / mp, 2), "cpu_s_per_mp": round(cpu / mp, 2),
           "fused_points": result.fused_points}
    for kind in ("photometric", "geometric"):
        errors, fills = [], []
        for name, (R, t) in zip(names, poses):
            depth = maps.read_map(maps.map_paths(dense, name, kind)[0])
            mh, mw = depth.shape
            Ks = stereo.scaled_K(K, T.W, T.H, mw, mh)
            _img, truth, ball = T.render(Ks, R, t, mw, mh)
            have = depth > 0
            errors.append(np.abs(depth - truth)[have & ball] / truth[have & ball])
            fills.append(have[ball].mean())
        e = np.concatenate(errors)
        row[kind] = {"median_error_pct": round(100 * float(np.median(e)), 3),
                     "p90_error_pct": round(100 * float(np.percentile(e, 90)), 3),
                     "ball_fill": round(float(np.mean(fills)), 3),
                     "ball_fill_inner_views": round(float(np.mean(fills[1:-1])), 3)}
    shutil.rmtree(dense, ignore_errors=True)
    return row


def real(quality, jobs, work):
    from uw_addon.dense import maps
    dense = work / f"real_{quality}"
    shutil.copytree(REAL / "images", dense / "images")
    shutil.copytree(REAL / "sparse", dense / "sparse")
    pixels = sum(cv2.imread(str(p), cv2.IMREAD_REDUCED_GRAYSCALE_8).size * 64 for p in (dense / "images").iterdir())
    result, wall, cpu = timed_run(dense, quality, jobs)
    mp = pixels / 1e6
    fills = [float((maps.read_map(maps.map_paths(dense, n, "geometric")[0]) > 0).mean())
             for n in sorted(p.name for p in (dense / "images").iterdir())]
    shutil.rmtree(dense, ignore_errors=True)
    return {"workload": "real (marychrisgo, 5 photos)", "quality": quality, "megapixels": round(mp, 2),
            "seconds": round(wall, 2), "s_per_mp": round(wall / mp, 2), "cpu_s_per_mp": round(cpu / mp, 2),
            "fused_points": result.fused_points, "geometric_fill_of_image": round(float(np.mean(fills)), 3)}

GROWTH_SPACING_DEG = 4.0


def growth(counts, quality, jobs, work):
    """Wall time per photo for surveys of ``counts`` photos of the ball scene, 4 degrees
    apart on an arc that grows with the count (a survey grows in extent, not in density):
    neighbours are bounded, so the time must grow linearly with the photos. (Spreading a
    fixed arc over more photos instead changes each photo's work: at 10 photos 18 degrees
    apart a photo has 2-4 usable sources, at 40 it has the preset's 8.)"""
    from tests.synthetic import ball_scene as T
    rows = []
    for count in counts:
        dense = work / f"growth_{count}"
        angles = np.radians(GROWTH_SPACING_DEG * (np.arange(count) - (count - 1) / 2))
        poses = [T.look_at((3.2 * np.cos(a), 3.2 * np.sin(a), 2.0), (0, 0, 0.4)) for a in angles]
        _K, _poses, names = T.make_scene(dense, poses=poses)
        result, wall, cpu = timed_run(dense, quality, jobs)
        rows.append({"photos": len(names), "seconds": round(wall, 2), "s_per_photo": round(wall / len(names), 3),
                     "cpu_s_per_photo": round(cpu / len(names), 3), "depth_maps": result.depth_maps})
        shutil.rmtree(dense, ignore_errors=True)
    first, last = rows[0], rows[-1]
    return {"workload": "growth", "quality": quality, "runs": rows,
            "time_ratio": round(last["seconds"] / first["seconds"], 2),
            "photo_ratio": round(last["photos"] / first["photos"], 2)}


def anchor(work):
    """pyarchinit's patchmatch_depth on the synthetic middle view, medium map size."""
    import ppg_core
    from tests.synthetic import ball_scene as T
    from uw_addon.dense import neighbours, stereo
    dense = work / "anchor"
    K, poses, names = T.make_scene(dense)
    views = neighbours.load_views(dense / "sparse")
    params = stereo.params_for("medium")
    view = views[names[2]]
    mw, mh = stereo.map_size(view.width, view.height, params.scale)
    Kr = stereo.scaled_K(view.K, view.width, view.height, mw, mh)
    grey = lambda v: stereo.prepare_image(cv2.imread(str(dense / "images" / v.name), cv2.IMREAD_GRAYSCALE), mw, mh)  # noqa: E731
    # Our maps put pixel (col, row) at K coordinate (col, row): ppg_core's "first pixel
    # centre at 0", so K goes in as it is.
    k = lambda M: (float(M[0, 0]), float(M[1, 1]), float(M[0, 2]), float(M[1, 2]))  # noqa: E731
    sources = []
    for s in view.sources:
        R, t = stereo.relative_pose(view.R, view.t, views[s].R, views[s].t)
        sources.append((grey(views[s]), k(Kr), R, t))
    t0 = time.perf_counter()
    depth, _normals, _cost = ppg_core.patchmatch_depth(grey(view), k(Kr), sources, tuple(view.depth_range))
    wall = time.perf_counter() - t0
    depth = np.asarray(depth)
    _img, truth, ball = T.render(Kr, view.R, view.t, mw, mh)
    have = depth > 0
    e = np.abs(depth - truth)[have & ball] / truth[have & ball]
    ours_t0 = time.perf_counter()
    ours, _cost = stereo.plane_sweep(grey(view), Kr, [(grey(views[s]), Kr, *stereo.relative_pose(view.R, view.t, views[s].R, views[s].t)) for s in view.sources[:params.neighbours]], view.depth_range, params)
    ours_wall = time.perf_counter() - ours_t0
    oe = np.abs(ours - truth)[(ours > 0) & ball] / truth[(ours > 0) & ball]
    shutil.rmtree(dense, ignore_errors=True)
    return {"workload": "anchor: one raw map, synthetic middle view, 320x240",
            "ppg_core": {"seconds": round(wall, 2), "median_error_pct": round(100 * float(np.median(e)), 3),
                         "ball_fill": round(float(have[ball].mean()), 3)},
            "ours_plane_sweep": {"seconds": round(ours_wall, 2), "median_error_pct": round(100 * float(np.median(oe)), 3),
                                 "ball_fill": round(float((ours > 0)[ball].mean()), 3)}}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quality", default="low,medium,high")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--real", action="store_true", help="also the real 5-photo workspace")
    parser.add_argument("--growth", default="10,40", help="photo counts for the growth run ('' to skip)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_dense_") as tmp:
        work = Path(tmp)
        for quality in filter(None, args.quality.split(",")):  # --quality "" runs none
            print(json.dumps(synthetic(quality, args.jobs, work)), flush=True)
            if args.real and REAL.is_dir():
                print(json.dumps(real(quality, args.jobs, work)), flush=True)
        if args.growth:
            print(json.dumps(growth([int(n) for n in args.growth.split(",")], "medium", args.jobs, work)),
                  flush=True)
        try:
            print(json.dumps(anchor(work)), flush=True)
        except ImportError:
            print(json.dumps({"workload": "anchor", "skipped": "ppg_core is not installed: "
                              ".venv/bin/pip install -r bench/requirements.txt"}), flush=True)


if __name__ == "__main__":
    main()
