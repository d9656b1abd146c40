"""Benchmark: exhaustive matching against vocabulary-tree retrieval on the same photos.

A lawn-mower survey rendered over the scene of tests/synthetic/dense_truth.py (seabed texture
not repeating in view, 640x480 Workbench renders at 4.2 m over the seabed; JPEG with the
EXIF focal length, as bench/bench_sparse_quality.py gives them), ``--strips`` x ``--stations``
photos with known cameras. Each matcher reconstructs it from scratch with the defaults
otherwise; printed per matcher: the pairs it matched, the matching time (the tree's build
included), registered photos, points, RMS, the camera-centre error against the truth (after a
similarity fit, in ground pixels) and the whole reconstruction's time. ``--pool`` runs the
same comparison on the real 20 frames of ../shared/datasets/underwater/multiview_subvo_pool.
The renders are kept in ``--work`` and reused, so each matcher can run on its own.

    .venv/bin/python bench/bench_matching.py [--strips 4 --stations 10] [--matchers exhaustive,vocabtree]
        [--vocabtree-images 20] [--work /tmp/bench_matching] [--pool]

What the figures decided: docs/decisions/matcher-default.md.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402,F401  (before pycolmap: uw_addon/deps.py)
import numpy as np  # noqa: E402

from bench_sparse_quality import photos_with_exif, pose_errors, umeyama  # noqa: E402
from tests.synthetic import dense_truth as dt  # noqa: E402
from uw_addon.io.colmap import read_model  # noqa: E402
from uw_addon.reconstruct.sfm import ReconstructOptions, run_reconstruct  # noqa: E402

POOL = ROOT.parent / "shared" / "datasets" / "underwater" / "multiview_subvo_pool"
ALTITUDE = 4.2
TILT = math.radians(10.0)


def grid_poses(strips: int, stations: int):
    """A lawn-mower at 4.2 m over the seabed: ``strips`` strips 1.6 m apart, ``stations``
    photos 1.2 m apart on each, every other strip run back (about 60 % side and 75 % forward
    overlap, as tests/synthetic/dense_truth.py's survey); each photo tilted 10 degrees fore or
    aft in turn and each strip 10 degrees to a side in turn, which a survey of flat ground needs
    for a well-posed focal length."""
    poses = []
    for row in range(strips):
        y = 1.6 * (row - (strips - 1) / 2)
        xs = 1.2 * (np.arange(stations) - (stations - 1) / 2)
        for k, x in enumerate(xs if row % 2 == 0 else xs[::-1]):
            lean = math.tan(TILT) * ALTITUDE
            target = np.array([x + lean * (1 if k % 2 else -1), y + lean * (1 if row % 2 else -1), 0.0])
            poses.append((np.array([x, y, ALTITUDE]), target, np.array([0.0, 1.0, 0.0])))
    return poses


def rendered_survey(work: Path, strips: int, stations: int):
    """The renders as photos with EXIF, and their truth; rendered once per size into ``work``."""
    folder = work / f"survey-{strips}x{stations}"
    photos = folder / "photos"
    truth_file = folder / "truth.npz"
    if not truth_file.is_file():
        import bpy
        shutil.rmtree(folder, ignore_errors=True)
        dt.build_blender_scene(bpy, seabed_repeats=1)
        cameras, depths = dt.render_views(bpy, folder / "renders", folder / "depth",
                                          grid_poses(strips, stations))
        photos_with_exif(SimpleNamespace(cameras=cameras, images_dir=folder / "renders"), photos)
        np.savez(truth_file, names=[c.name for c in cameras], R=[c.R for c in cameras],
                 t=[c.t for c in cameras], ground_px=dt.ground_sampling_distance(cameras, depths))
    saved = np.load(truth_file)
    cameras = [SimpleNamespace(name=str(n), R=R, t=t) for n, R, t in zip(saved["names"], saved["R"], saved["t"])]
    return photos, SimpleNamespace(cameras=cameras), float(saved["ground_px"])


def centre_error(workspace: Path, truth) -> float:
    """RMS camera-centre error against the truth after a similarity fit (world units)."""
    model = read_model(workspace / "sparse" / "0")
    true = {Path(c.name).stem: -c.R.T @ c.t for c in truth.cameras}
    images = [im for im in model.images.values() if Path(im.name).stem in true]
    estimated = np.array([im.center for im in images])
    target = np.array([true[Path(im.name).stem] for im in images])
    return pose_errors(model, truth, umeyama(estimated, target))[0]


def run(photos, workspace, matcher, vocabtree_images, truth=None, ground_px=None) -> dict:
    shutil.rmtree(workspace, ignore_errors=True)
    started = time.perf_counter()
    result = run_reconstruct(photos, workspace, ReconstructOptions(matcher=matcher, undistort=False,
                                                                   vocabtree_images=vocabtree_images))
    row = {"matcher": matcher, "photos": result.images, "pairs": result.matched_pairs,
           "match_s": result.phase_seconds.get("match"), "registered": result.registered,
           "points": result.points, "rms_px": round(result.rms_after, 3),
           "total_s": round(time.perf_counter() - started, 1)}
    if truth is not None:
        row["centre_error_ground_px"] = round(centre_error(workspace, truth) / ground_px, 3)
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--strips", type=int, default=4)
    parser.add_argument("--stations", type=int, default=10)
    parser.add_argument("--matchers", default="exhaustive,vocabtree")
    parser.add_argument("--vocabtree-images", type=int, default=20)
    parser.add_argument("--work", default="/tmp/bench_matching")
    parser.add_argument("--pool", action="store_true", help="the real pool frames instead of the render")
    args = parser.parse_args(argv)
    work = Path(args.work)
    if args.pool:
        photos, truth, ground_px, name = POOL, None, None, "pool"
    else:
        photos, truth, ground_px = rendered_survey(work, args.strips, args.stations)
        name = f"survey-{args.strips}x{args.stations}"
    for matcher in filter(None, args.matchers.split(",")):  # "" renders only
        row = run(photos, work / f"ws-{name}-{matcher}", matcher, args.vocabtree_images, truth, ground_px)
        print(json.dumps({"set": name, **row}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
