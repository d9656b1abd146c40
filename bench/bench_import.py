"""Import speed: a 1,000,000-point COLMAP model, our read + Blender build vs pycolmap's read.

    PYTHONPATH=. .venv/bin/python bench/bench_import.py [--points N] [--repeat K]

The model is made once with pycolmap.synthesize_dataset (2 images, tracks of 2)
into bench/out/import_<N>/ and reused. Both sides read the same files in this
one process; the best of K runs of each is compared (the bar: <= 2x).
Also prints the read and build times of the real models in ../shared/datasets.
"""

import argparse
import sys
import time
from pathlib import Path

import bpy  # before pycolmap (uw_addon/deps.py: import order)

from uw_addon import deps, import_model
from uw_addon.blender import import_scene
from uw_addon.io.workspace import locate

ROOT = Path(__file__).resolve().parent.parent

pycolmap = deps.pycolmap()
DATASETS = ROOT.parent / "shared" / "datasets"


def make_model(points: int) -> Path:
    folder = ROOT / "bench" / "out" / f"import_{points}"
    if (folder / "points3D.bin").is_file():
        return folder
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, 2
    options.num_points3D, options.track_length = points, 2
    options.num_points2D_without_point3D = 0
    reconstruction = pycolmap.synthesize_dataset(options)
    folder.mkdir(parents=True, exist_ok=True)
    reconstruction.write_binary(str(folder))
    return folder


def best_of(repeat, function):
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return min(times)


def ours(folder, repeat):
    """Best (read, build) of ``repeat`` imports into a fresh empty scene (the reset not timed)."""
    runs = []
    for _ in range(repeat):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        options = import_model.ImportOptions(str(folder), import_photos=False)
        started = time.perf_counter()
        plan = import_model.load(options)
        read = time.perf_counter() - started
        import_scene.build(plan, options)
        runs.append((read, time.perf_counter() - started - read))
    return min(runs, key=sum)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    folder = make_model(args.points)
    size = sum(p.stat().st_size for p in folder.iterdir()) / 2**20
    pycolmap_s = best_of(args.repeat, lambda: pycolmap.Reconstruction(str(folder)))
    read_s, build_s = ours(folder, args.repeat)
    ours_s = read_s + build_s
    ratio = ours_s / pycolmap_s
    print(f"model: {args.points:,} points, {size:.0f} MiB ({folder})")
    print(f"pycolmap read                 : {pycolmap_s:6.3f} s")
    print(f"ours: read + build in Blender : {ours_s:6.3f} s  (read {read_s:.3f} s, build {build_s:.3f} s)")
    print(f"ratio                         : {ratio:6.2f}x  (bar: <= 2x) {'PASS' if ratio <= 2 else 'FAIL'}")
    for relative in ("statue_of_liberty_colmap", "sbcv_colmap_examples_sceaux/colmap_example_model_txt",
                     "batmobile_colmap312_rigs_frames", "marychrisgo_colmap_dense_poisson"):
        path = DATASETS / relative
        if not path.is_dir():
            continue
        theirs = best_of(args.repeat, lambda: pycolmap.Reconstruction(
            locate(path).model_dir.as_posix()))
        read_s, build_s = ours(path, args.repeat)
        print(f"{relative}: pycolmap read {theirs:.3f} s; ours read {read_s:.3f} s + build {build_s:.3f} s "
              "(meshes included)")
    return 0 if ratio <= 2 else 1


if __name__ == "__main__":
    sys.exit(main())
