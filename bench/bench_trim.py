"""Cocoon trimming bench: ground truth, real data with renders, speed.

    .venv/bin/python bench/bench_trim.py [--skip-truth] [--skip-sheets] [--skip-real] [--skip-speed]

"today" is the classification of commit TODAY (the centroid rule), read from git and
run in the same process on the same arrays, beside the current one.

1. Ground truth: a wreck on a seabed, surveyed patch sampled into 150k points at
   two noise levels, meshed by real Poisson (pycolmap) with the cocoon kept; faces
   labelled by the distance from their centroid to the TRUE surface. Prints the
   area-weighted precision and recall of the removed faces and the kept share of
   the true surface (targets: >= 0.97, >= 0.97, >= 99%).
2. Sheets: a hull standing over an unseen gap on a seabed (tests/synthetic/trim_scene.py),
   150k points, Poisson bridging hull and seabed with sheets; each face labelled by 16
   points of its area against the true surfaces; uniform points, then a seabed sampled
   1.5x sparser than the hull. Points only and points+cameras (targets >= 0.98 each).
3. Real data: marychrisgo_colmap_dense_poisson (imported with the project's
   importer: sparse points, cameras, Poisson mesh with density) and
   meshroom_textured_tabletop (an OBJ: no points, geometric criteria only: the removed
   area, today's and now). Workbench renders before (cocoon in red) and after, under
   bench/out/trim/.
4. Speed: 1M faces against 1M points (and 50 cameras): the classification, today's
   and now, then the whole Blender path (read, classify, preview, delete).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap: uw_addon/deps.py)
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "trim"
DATASETS = ROOT.parent / "shared" / "datasets"


from tests.synthetic import trim_scene as ts  # noqa: E402
from uw_addon import trim  # noqa: E402
from uw_addon.blender import trim as blender_trim  # noqa: E402
from uw_addon.geometry.mesh import face_geometry  # noqa: E402

TODAY = "64c0289"  # the centroid rule, for comparison


def _today():
    """The core classification as it was at TODAY (uw_addon/trim/cocoon.py from git, run
    against the current geometry package), or None outside a git checkout."""
    import subprocess
    import types
    try:
        source = subprocess.run(["git", "-C", str(ROOT), "show", f"{TODAY}:uw_addon/trim/cocoon.py"],
                                capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    module = types.ModuleType("uw_addon.trim.cocoon_today")
    module.__package__ = "uw_addon.trim"
    sys.modules[module.__name__] = module  # dataclasses look their module up
    exec(compile(source, f"{TODAY}:uw_addon/trim/cocoon.py", "exec"), module.__dict__)
    return module


today = _today()


def ground_truth():
    print("== 1. ground truth: wreck on a seabed, real Poisson cocoon ==")
    ok = True
    for noise in (0.006, 0.03):
        started = time.perf_counter()
        scene = ts.make_scene(OUT / f"truth_{noise}", noise=noise, count=150_000, depth=9)
        built = time.perf_counter() - started
        areas = face_geometry(scene.vertices, scene.triangles).areas
        print(f"noise {noise * 1000:.0f} mm (spacing {scene.spacing * 1000:.0f} mm): "
              f"{len(scene.triangles)} faces, true cocoon {scene.truth_cocoon.mean():.1%} of faces, "
              f"{areas[scene.truth_cocoon].sum() / areas.sum():.1%} of area (built in {built:.0f} s)")
        for label, kwargs in (("points+cameras+density", dict(points=scene.points, cameras=scene.cameras,
                                                               density=scene.density)),
                              ("points only", dict(points=scene.points)),
                              ("geometric (no points)", dict(points=None, density=scene.density))):
            for which, module in (("today", today), ("now", trim)):
                if module is None:
                    continue
                started = time.perf_counter()
                result = module.classify(scene.vertices, scene.triangles, **kwargs)
                seconds = time.perf_counter() - started
                precision, recall, kept = ts.area_scores(scene.truth_cocoon, result.cocoon, result.area)
                again = module.classify(scene.vertices, scene.triangles[~result.cocoon], **kwargs,
                                        reference=result.reference)
                line = (f"  {label:24s} {which:5s} precision {precision:.4f}  recall {recall:.4f}  "
                        f"true surface kept {kept:.2%}  second run removes {again.faces_removed}  "
                        f"({seconds:.2f} s)")
                if which == "now" and label.startswith("points+cameras"):
                    passed = precision >= 0.97 and recall >= 0.97 and kept >= 0.99 and again.faces_removed == 0
                    ok &= passed
                    line += "  PASS" if passed else "  FAIL"
                print(line)
    return ok


def sheets():
    print("== 2. sheets between a hull and the seabed, real Poisson ==")
    ok = True
    for sparse in (1.0, 1.5):
        started = time.perf_counter()
        scene = ts.make_sheets_scene(OUT / f"sheets_{sparse}", size=1.0, count=150_000, depth=9,
                                     noise=0.004, sparse=sparse, truth_cell=0.01)
        built = time.perf_counter() - started
        areas = face_geometry(scene.vertices, scene.triangles).areas
        print(f"seabed spacing {sparse:.1f}x the hull's (hull tolerance {scene.tolerance * 1000:.0f} mm): "
              f"{len(scene.triangles)} faces, spurious {areas[scene.truth_cocoon].sum() / areas.sum():.1%} "
              f"of the area (built in {built:.0f} s)")
        for label, kwargs in (("points only", dict(points=scene.points)),
                              ("points+cameras", dict(points=scene.points, cameras=scene.cameras)),
                              ("geometric (no points)", dict(points=None, density=scene.density))):
            for which, module in (("today", today), ("now", trim)):
                if module is None:
                    continue
                started = time.perf_counter()
                result = module.classify(scene.vertices, scene.triangles, **kwargs)
                seconds = time.perf_counter() - started
                precision, recall, kept = ts.area_scores(scene.truth_cocoon, result.cocoon, result.area)
                line = (f"  {label:22s} {which:5s} precision {precision:.4f}  recall {recall:.4f}  "
                        f"true surface kept {kept:.2%}  ({seconds:.2f} s)")
                if which == "now" and label != "geometric (no points)":
                    again = trim.classify(scene.vertices, scene.triangles[~result.cocoon], **kwargs)
                    passed = precision >= 0.98 and recall >= 0.98
                    ok &= passed
                    line += f"  second run removes {again.faces_removed}" + ("  PASS" if passed else "  FAIL")
                print(line)
    return ok


def _workbench(bpy, obj, path, color_type, cocoon=None):
    """A Workbench render of ``obj`` from a fixed oblique view; cocoon faces in red."""
    from mathutils import Matrix
    scene = bpy.context.scene
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x, scene.render.resolution_y = 960, 720
    scene.render.image_settings.file_format = "PNG"
    shading = scene.display.shading
    shading.light = "STUDIO"
    shading.color_type = color_type
    mesh = obj.data
    if cocoon is not None:
        loop_total = np.empty(len(mesh.polygons), np.int32)
        mesh.polygons.foreach_get("loop_total", loop_total)
        colours = np.where(np.repeat(cocoon, loop_total)[:, None], [0.9, 0.1, 0.1, 1.0], [0.75, 0.75, 0.75, 1.0])
        attribute = mesh.color_attributes.get("bench_cocoon") or mesh.color_attributes.new(
            "bench_cocoon", "BYTE_COLOR", "CORNER")
        attribute.data.foreach_set("color", colours.astype(np.float32).ravel())
        mesh.color_attributes.active_color = attribute
        shading.color_type = "VERTEX"
    elif mesh.color_attributes.get("bench_cocoon") is not None:
        mesh.color_attributes.remove(mesh.color_attributes["bench_cocoon"])
        if len(mesh.color_attributes):  # the reconstruction's own colours
            mesh.color_attributes.active_color = mesh.color_attributes[0]
    for other in scene.objects:
        other.hide_render = other is not obj
    cam = scene.camera
    if cam is None or cam.get("bench") is None:
        # Frame the bulk of the vertices (stray pieces aside), looking along the
        # surface's normal (PCA), from the reconstruction's cameras' side if known.
        from uw_addon.blender.mesh import mesh_vertices
        world = blender_trim._world(mesh_vertices(mesh)[::7], np.array(obj.matrix_world))
        low, high = np.percentile(world, [2, 98], axis=0)
        centre, size = (low + high) / 2, (high - low).max()
        axes = np.linalg.eigh(np.cov((world - centre).T))[1]
        normal, across = axes[:, 0], axes[:, 2]
        shots = [np.array(o.matrix_world.translation) for o in scene.objects if o.get("uw_role") == "camera"]
        side = np.mean(shots, axis=0) - centre if shots else np.array([0.9, -1.3, 1.1])
        normal = normal if normal @ side > 0 else -normal
        cam = bpy.data.objects.new("bench camera", bpy.data.cameras.new("bench camera"))
        cam["bench"] = True
        scene.collection.objects.link(cam)
        eye = centre + size * (1.6 * normal + 0.6 * across)
        forward = (centre - eye) / np.linalg.norm(centre - eye)
        right = np.cross(forward, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        matrix = np.eye(4)
        matrix[:3, 0], matrix[:3, 1], matrix[:3, 2], matrix[:3, 3] = right, up, -forward, eye
        cam.matrix_world = Matrix(matrix.tolist())
        cam.data.clip_end = size * 10
        scene.camera = cam
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    print(f"    render: {path.relative_to(ROOT)}")


def _trim_and_render(bpy, obj, name, after_colour):
    started = time.perf_counter()
    data = blender_trim.gather(obj)
    result = blender_trim.classify(data)
    seconds = time.perf_counter() - started
    summary = result.summary()
    removed_area = float(result.area[result.cocoon].sum())
    print(f"  {name}: {summary['faces_before']} faces, {summary['faces_removed']} removed, "
          f"{removed_area:.4g} of {result.area.sum():.4g} square units "
          f"({summary['area_removed_fraction']:.2%} of the area); criteria: {summary['mode']}; "
          f"points: {data.points_name} ({0 if data.points is None else len(data.points)}), "
          f"cameras: {0 if data.cameras is None else len(data.cameras)} ({seconds:.2f} s)")
    for warning in summary["warnings"]:
        print(f"    warning: {warning}")
    if today is not None:
        old = today.classify(data.vertices, data.triangles, data.points, data.cameras, data.density,
                             reference=data.reference)
        old_cocoon, _ = blender_trim.polygon_vote(data.triangle_polygon, data.polygon_count, old.cocoon, old.area)
        print(f"    today ({TODAY}): {int(old_cocoon.sum())} removed, {result.area[old_cocoon].sum():.4g} "
              f"square units ({result.area[old_cocoon].sum() / result.area.sum():.2%}); "
              f"{int((old_cocoon & ~result.cocoon).sum())} of them kept now")
        _workbench(bpy, obj, OUT / f"{name}_before_today.png", after_colour, old_cocoon)
    _workbench(bpy, obj, OUT / f"{name}_before.png", after_colour, result.cocoon)
    blender_trim.write_preview(obj, result)
    blender_trim.delete_faces(obj, result.cocoon, result.trim_result.reference)
    _workbench(bpy, obj, OUT / f"{name}_after.png", after_colour)
    again = blender_trim.classify(blender_trim.gather(obj))
    print(f"    second run removes {again.summary()['faces_removed']} faces")
    return summary


def real_data():
    print("== 3. real data ==")
    import bpy

    from uw_addon import import_model
    from uw_addon.blender import import_scene
    workspace = DATASETS / "marychrisgo_colmap_dense_poisson"
    if workspace.is_dir():
        bpy.ops.wm.read_homefile(use_empty=True)
        plan = import_model.load(import_model.ImportOptions(path=str(workspace), import_photos=False))
        import_scene.build(plan, import_model.ImportOptions(path=str(workspace), import_photos=False))
        meshes = [o for o in bpy.data.objects if o.get("uw_role") == "mesh"]
        _trim_and_render(bpy, meshes[0], "marychrisgo", "VERTEX")
    else:
        print("  marychrisgo_colmap_dense_poisson: not present")
    obj_path = DATASETS / "meshroom_textured_tabletop" / "texturedMesh.obj"
    if obj_path.is_file():
        bpy.ops.wm.read_homefile(use_empty=True)
        bpy.ops.wm.obj_import(filepath=str(obj_path))
        obj = [o for o in bpy.context.scene.objects if o.type == "MESH"][0]
        _trim_and_render(bpy, obj, "meshroom_tabletop", "TEXTURE")
    else:
        print("  meshroom_textured_tabletop: not present")


def speed():
    print("== 4. speed: 1M faces against 1M points ==")
    rng = np.random.default_rng(0)
    n = 708  # (n-1)^2 * 2 = 1.0M triangles: a 20 m sheet, the points cover its middle 60%
    xs, ys = np.meshgrid(np.linspace(-10, 10, n), np.linspace(-10, 10, n))
    zs = 0.2 * np.sin(xs) * np.cos(0.7 * ys)
    vertices = np.stack([xs.ravel(), ys.ravel(), zs.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    triangles = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    px, py = rng.uniform(-7.7, 7.7, (2, 1_000_000))
    points = np.stack([px, py, 0.2 * np.sin(px) * np.cos(0.7 * py) + rng.normal(0, 0.005, len(px))], 1)
    cameras = ts.survey_cameras(step=2.2)
    print(f"  {len(triangles)} faces, {len(points)} points, {len(cameras)} cameras")
    print(f"  load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
          "(other work on the machine stretches wall time; CPU time is given beside it)")
    core = None
    for which, module in (("today", today), ("now", trim)):
        if module is None:
            continue
        for label, shots in (("points only", None), ("points+cameras", cameras)):
            started, cpu = time.perf_counter(), time.process_time()
            result = module.classify(vertices, triangles, points, shots)
            wall = time.perf_counter() - started
            print(f"  classification, {label:15s} {which:5s}: {wall:.2f} s wall, "
                  f"{time.process_time() - cpu:.2f} s CPU (target 15 s), {result.faces_removed} faces marked")
            if which == "now":
                core = max(core or 0.0, wall)

    import bpy

    from uw_addon.blender.mesh import mesh_from_arrays
    bpy.ops.wm.read_homefile(use_empty=True)
    obj = bpy.data.objects.new("big", mesh_from_arrays("big", vertices, triangles))
    cloud = bpy.data.objects.new("big points", mesh_from_arrays("big points", points))
    for o in (obj, cloud):
        bpy.context.scene.collection.objects.link(o)
    times = {}
    cpu = time.process_time()
    started = time.perf_counter()
    data = blender_trim.gather(obj, cloud)
    times["read"] = time.perf_counter() - started
    data.cameras = cameras  # the same cameras as the core run
    started = time.perf_counter()
    polygons = blender_trim.classify(data)
    times["classify"] = time.perf_counter() - started
    started = time.perf_counter()
    blender_trim.write_preview(obj, polygons)
    times["preview"] = time.perf_counter() - started
    started = time.perf_counter()
    removed = blender_trim.delete_faces(obj, polygons.cocoon, polygons.trim_result.reference)
    times["delete"] = time.perf_counter() - started
    total = sum(times.values())
    print("  Blender: " + ", ".join(f"{k} {v:.2f} s" for k, v in times.items())
          + f"; in all {total:.2f} s wall, {time.process_time() - cpu:.2f} s CPU (target 25 s); "
            f"{removed} faces deleted, "
            f"{len(obj.data.polygons)} left")
    return core <= 15 and total <= 25


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-truth", action="store_true")
    parser.add_argument("--skip-sheets", action="store_true")
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--skip-speed", action="store_true")
    args = parser.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    ok = True
    if today is None:
        print(f"(today's figures need the git history: commit {TODAY} not found)")
    if not args.skip_truth:
        ok &= ground_truth()
    if not args.skip_sheets:
        ok &= sheets()
    if not args.skip_real:
        real_data()
    if not args.skip_speed:
        ok &= speed()
    print("ALL TARGETS MET" if ok else "SOME TARGETS MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
