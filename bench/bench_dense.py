"""Dense-surface bench: the synthetic ground truth, today's sparse mesh, the dense stage.

    .venv/bin/python bench/bench_dense.py [--skip-truth] [--skip-real] [--only sceaux|pool]

1. Ground truth (tests/synthetic/dense_truth.py): the rendered dive survey (24 views, true
   cameras, Blender's Z pass). Prints the generation time, today's sparse Poisson
   mesh scored Tanks-and-Temples style at 4 ground pixels (raw with its cocoon,
   trimmed as the pipeline trims, and the sparse points), and, when uw_addon.dense
   exists, the dense stage's depth maps and fused mesh, with the ratio of each figure
   to its reference (the targets: depth error <= 1 %, fill >= 80 %, F >= 0.90; and the
   sparse baseline).
2. Real data (when ../shared/datasets has them): sceaux_castle (11 photos) and
   underwater/multiview_subvo_pool (20 frames) reconstructed with
   uw_addon.reconstruct, meshed sparse (today) and dense (when available), trimmed,
   and rendered with Workbench from a viewpoint halfway between two registered
   cameras, under bench/out/dense/.

What the figures decided: docs/decisions/dense-stereo-presets.md, dense-source-selection.md,
dense-fusion-min-pixels.md and dense-cpu-plane-sweep.md.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap: uw_addon/deps.py)
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "dense"
DATASETS = ROOT.parent / "shared" / "datasets"
TOLERANCE_PX = 4.0
TARGETS = {"median_relative_error": 0.01, "fill": 0.80, "f_score": 0.90}

from tests.synthetic import dense_truth as dt  # noqa: E402

from tests.synthetic.views import between_view, view_camera  # noqa: E402
from uw_addon.dense.stage import DenseOptions, run_dense  # noqa: E402


def _line(label, scores, reference=None):
    text = (f"  {label:28s} F {scores['f_score']:.3f}  precision {scores['precision']:.3f}  "
            f"completeness {scores['completeness']:.3f}  median error {scores['median_error_ground_px']:.2f} px")
    if reference is not None and reference["f_score"] > 0:
        text += f"  (F x{scores['f_score'] / reference['f_score']:.2f} of sparse)"
    print(text)


# ----------------------------------------------------------------------------- 1. ground truth

def ground_truth():
    print("== 1. ground truth: rendered dive survey ==")
    folder = OUT / "truth"
    shutil.rmtree(folder, ignore_errors=True)
    truth = dt.make_scene(folder)
    print(f"scene: {len(truth.cameras)} views {dt.WIDTH}x{dt.HEIGHT}, "
          + ", ".join(f"{k} {v:.1f} s" for k, v in truth.seconds.items())
          + f"; {truth.sparse_points} sparse points ({truth.pairs} pairs); ground pixel "
          f"{truth.ground_px * 1000:.2f} mm, tolerance {TOLERANCE_PX:g} px = "
          f"{TOLERANCE_PX * truth.ground_px * 1000:.1f} mm")
    started = time.perf_counter()
    sparse = dt.sparse_baseline(truth, folder, TOLERANCE_PX)
    print(f"sparse baseline (today), scored in {time.perf_counter() - started:.0f} s:")
    for label, scores in sparse.items():
        _line(label, scores)
    started = time.perf_counter()
    result = run_dense(truth.dense_dir, DenseOptions(quality="medium"))
    seconds = time.perf_counter() - started
    print(f"dense stage: {seconds:.0f} s: {result}")
    for label, depth in dt.dense_depth_scores(truth).items():
        print(f"  depth maps, {label} pixels: median relative error {depth['median_relative_error']:.4f} "
              f"(x{depth['median_relative_error'] / TARGETS['median_relative_error']:.2f} of the 1 % target), "
              f"fill {depth['fill']:.1%} (x{depth['fill'] / TARGETS['fill']:.2f} of the 80 % target)")
    dense = dt.dense_mesh_scores(truth, folder, TOLERANCE_PX)
    for label, scores in dense.items():
        _line(f"dense {label}", scores, sparse[label])
    print(f"  dense trimmed F is x{dense['trimmed']['f_score'] / TARGETS['f_score']:.2f} of the 0.90 target")


# ----------------------------------------------------------------------------- 2. real data

CASES = {
    "sceaux": (DATASETS / "sceaux_castle" / "images", dict(matcher="exhaustive", max_image_size=1600)),
    "pool": (DATASETS / "underwater" / "multiview_subvo_pool", dict(matcher="sequential")),
}


def render_mesh(vertices, faces, colors, view, path):
    """A Workbench render (studio light; vertex colours when there are any) of a mesh."""
    import bpy
    from uw_addon.blender.mesh import mesh_from_arrays
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    mesh = mesh_from_arrays("mesh", vertices, faces, point_colors=colors)
    obj = bpy.data.objects.new("mesh", mesh)
    scene.collection.objects.link(obj)
    view_camera(scene, view, float(np.ptp(vertices, axis=0).max()), 960)
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "VERTEX" if colors is not None else "MATERIAL"
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    print(f"    render: {path.relative_to(ROOT)}")


def mesh_and_render(name, label, mesh, points, model, view):
    """Trim a Poisson mesh as the pipeline does and render it."""
    from uw_addon.geometry.camera import cameras_from_model
    from uw_addon.trim import classify
    cameras = cameras_from_model(model)
    faces = mesh.faces[:, :3]
    result = classify(mesh.vertices, faces, points, cameras, mesh.attributes.get("value"))
    kept = faces[~result.cocoon]
    used, inverse = np.unique(kept.ravel(), return_inverse=True)
    vertices, kept = mesh.vertices[used], inverse.reshape(kept.shape)
    colors = mesh.colors[used] if mesh.colors is not None else None
    print(f"  {label}: {len(faces)} faces, {int(result.cocoon.sum())} cocoon faces trimmed")
    render_mesh(vertices, kept, colors, view, OUT / f"{name}_{label}.png")


def real_data(only=None):
    print("== 2. real data: sparse (today) and dense meshes rendered between two photos ==")
    from uw_addon.io.colmap import read_model
    from uw_addon.surface.meshing import MeshOptions, mesh_from_model, poisson_mesh
    from uw_addon.io.ply import read_ply
    from uw_addon.reconstruct import ReconstructOptions, run_reconstruct
    for name, (images, settings) in CASES.items():
        if only and name != only:
            continue
        if not images.is_dir():
            print(f"{name}: {images} is not present; skipped")
            continue
        workspace = OUT / "work" / name
        started = time.perf_counter()
        result = run_reconstruct(images, workspace, ReconstructOptions(**settings))
        print(f"{name}: {result.registered}/{result.images} photos registered, {result.points} points "
              f"({time.perf_counter() - started:.0f} s)")
        model = read_model(workspace / "dense" / "sparse")
        view = between_view(model)
        print(f"  viewpoint halfway between {view[4][0]} and {view[4][1]}")
        started = time.perf_counter()
        sparse = read_ply(mesh_from_model(model, workspace / "sparse-poisson.ply", MeshOptions()))
        print(f"  sparse Poisson mesh: {time.perf_counter() - started:.0f} s")
        mesh_and_render(name, "sparse", sparse, model.points.xyz, model, view)
        started = time.perf_counter()
        dense_result = run_dense(workspace / "dense", DenseOptions(quality="medium"))
        print(f"  dense stage: {time.perf_counter() - started:.0f} s: {dense_result}")
        fused = read_ply(workspace / "dense" / "fused.ply")
        dense = read_ply(poisson_mesh(fused.vertices, fused.normals, fused.colors,
                                      workspace / "dense-poisson.ply", MeshOptions()))
        print(f"  fused points: {len(fused.vertices)}; dense Poisson mesh: {len(dense.faces)} faces")
        mesh_and_render(name, "dense", dense, fused.vertices, model, view)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--skip-truth", action="store_true")
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--only", choices=sorted(CASES))
    args = parser.parse_args()
    import pycolmap
    pycolmap.logging.minloglevel = 2
    OUT.mkdir(parents=True, exist_ok=True)
    if not args.skip_truth:
        ground_truth()
    if not args.skip_real:
        if not DATASETS.is_dir():
            print(f"real data: {DATASETS} is not present; skipped")
        else:
            real_data(args.only)
    return 0


if __name__ == "__main__":
    sys.exit(main())
