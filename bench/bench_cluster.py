"""Benchmark: the per-photo stage (the dense stage's depth maps) on a Dask cluster of one worker
against two, on the same photos.

A real cluster on this machine (``dask scheduler``, ``dask worker`` processes of one thread,
``tests/synthetic/dask_cluster.py``); the survey is the ball-on-ground scene of ``tests/synthetic/ball_scene.py``
with ``--photos`` views (640x480) at ``--quality``. Each run starts from a fresh copy of the
workspace (no map to reuse), without fusion (one node's work, not the cluster's). Prints both
wall times, the ratio (the target: at least 1.7x faster with two workers) and the machine's load,
which on a shared machine moves the figure.

    .venv/bin/python bench/bench_cluster.py [--photos 12] [--quality medium] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

import cv2  # noqa: E402,F401  (before pycolmap)

TARGET = 1.7


def timed_run(template: Path, work: Path, workers: int, quality: str) -> dict:
    from tests.synthetic.dask_cluster import local_cluster
    from uw_addon.dense.stage import DenseOptions, run_dense

    dense = work / f"dense_{workers}"
    shutil.copytree(template, dense)
    with local_cluster(workers, work / f"dask_{workers}") as address:
        started = time.perf_counter()
        result = run_dense(dense, DenseOptions(quality=quality, fuse=False), cluster=address)
        seconds = time.perf_counter() - started
    return {"workers": workers, "seconds": round(seconds, 2), "depth_maps": result.depth_maps}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=int, default=12)
    parser.add_argument("--quality", default="medium", choices=("low", "medium", "high"))
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    from tests.synthetic import ball_scene as scene

    with tempfile.TemporaryDirectory(prefix="bench_cluster_") as tmp:
        work = Path(tmp)
        template = work / "survey" / "dense"
        scene.make_scene(template, count=args.photos)
        load_before = os.getloadavg()
        runs = [timed_run(template, work, workers, args.quality) for workers in (1, 2)]
        load_after = os.getloadavg()
    ratio = runs[0]["seconds"] / runs[1]["seconds"]
    figures = {"photos": args.photos, "quality": args.quality, "cores": os.cpu_count(), "runs": runs,
               "speed_up": round(ratio, 2), "target": TARGET,
               "load_average_before": [round(x, 2) for x in load_before],
               "load_average_after": [round(x, 2) for x in load_after]}
    if args.json:
        print(json.dumps(figures))
    else:
        for run in runs:
            print(f"{run['workers']} worker{'s' if run['workers'] > 1 else ''}: {run['seconds']:7.2f} s "
                  f"({run['depth_maps']} depth maps of {args.photos} photos, {args.quality})")
        print(f"two workers: {ratio:.2f}x faster (target {TARGET}x); {os.cpu_count()} cores, load average "
              f"{load_before[0]:.2f} before, {load_after[0]:.2f} after")
    return figures


if __name__ == "__main__":
    main()
