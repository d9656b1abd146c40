"""Texturing: the per-face best photo against the graph-cut texture, and the cost of each step at size.

    python bench/bench_texture.py [--skip-synthetic] [--skip-large] [--skip-real] [--only pool|sceaux]
                                  [--dense-work bench/out/dense/work] [--faces 1000000]
                                  [--photos 45] [--photo-size 4000x3000] [--pages 4] [--page-size 8192]

1. The synthetic survey (tests/synthetic/texture_truth.py: Blender renders of a textured scene, photos
   +-1 EV and +-10% per channel apart, 3 held-out viewpoints): PSNR on the covered pixels of
   the held-out renders (after a per-channel gain and offset fit), the seam step (mean
   |difference| of both sides' mean colour along each seam edge), faces without a photo and
   how many were filled, for: the per-face best photo at git 64c0289 (loaded from git when the
   history is there), today's choice in the new code (``view_selection="best"``, no levelling,
   no filling) and the new default. Renders side by side are saved in the work folder.
2. A large flat survey: a mesh of ``--faces`` faces, ``--photos`` photos of ``--photo-size``
   (made with numpy: a smooth colour pattern on the plane, JPEG), textured into ``--pages``
   pages of ``--page-size`` in a child process: the seconds and the process' peak memory after
   each step (unwrap, selection, levelling, filling, painting). The target: 1M faces
   into 4 x 8192 within 10 minutes and 6 GiB (the whole budget filled: matching the photos'
   resolution is off here, as on a survey whose photos hold more than the budget). The
   machine is shared (2 cores): the figures say what it did here, with the load average beside them.

3. Real data (``--skip-real`` to skip): the workspaces that bench/bench_dense.py reconstructed and
   meshed densely (``--dense-work``, default bench/out/dense/work/{pool,sceaux}: COLMAP's sparse/0,
   dense/ with the undistorted photos, dense-poisson.ply). The dense Poisson mesh is trimmed as the
   pipeline trims it (uw_addon/surface/build.py: the cocoon test against the fused points and the
   undistorted cameras) and textured from the undistorted photos twice, into the pipeline's pages
   (4 x 4096): the per-face best photo at git 64c0289 (its own defaults) and the new default
   TextureOptions. Printed per variant: faces, faces without a photo, black faces (all their texels
   pure black), the seam step (texture_truth.seam_step), seconds; and the new/today seam-step ratio.
   Both are rendered (OBJ into Blender, Workbench, TEXTURE colour, FLAT light) from a viewpoint
   halfway between two neighbouring registered cameras, side by side (today | new) in
   ``<work>/{pool,sceaux}_today_new.png``.

Output (photos, renders) goes under bench/out/texture/ (``--work``).

What the figures decided: docs/decisions/texture-view-selection.md, texture-unwrap.md,
texture-levelling.md and texture-photo-resolution.md.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
import cv2  # noqa: E402  (before pycolmap and bpy: uw_addon/deps.py)
import numpy as np  # noqa: E402

BEFORE = "64c0289"  # the per-face best photo, for comparison


def load_before():
    """The texture module as it was at BEFORE (from git), or None without the history."""
    try:
        source = subprocess.run(["git", "-C", str(ROOT), "show", f"{BEFORE}:uw_addon/surface/texture.py"],
                                capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp()) / "texture_before.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("uw_addon.surface._texture_before", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def synthetic(folder: Path) -> None:
    import bpy
    from tests.synthetic import texture_truth as tt
    from uw_addon.surface.texture import TextureOptions
    options = dict(page_size=2048, max_pages=2)
    scene = tt.make_scene(folder)
    print(f"synthetic survey: {len(scene.cameras)} photos (EV {np.round(scene.exposures, 2).tolist()}), "
          f"{len(scene.faces)} faces, made in {scene.seconds['total']:.1f} s")
    variants = {"today (best, no levelling)": TextureOptions(**options, view_selection="best", level_colours=False,
                                                            fill_unseen=False),
                "new": TextureOptions(**options)}
    results = tt.compare(bpy, scene, variants)
    before = load_before()
    if before is not None:
        textured = before.texture_mesh(scene.vertices, scene.faces, scene.cameras, before.TextureOptions(**options))
        today = results["today (best, no levelling)"]["textured"]
        same_choice = np.array_equal(textured.face_camera, today.face_camera)
        equal = np.mean([np.mean((a == b).all(axis=2)) for a, b in zip(textured.pages, today.pages)])
        print(f"code before issue 12 (git {BEFORE}): {len(textured.pages)} pages for max_pages 2, faces without a "
              f"photo {int((textured.face_camera < 0).sum())}; same photo per face as today's mode of the new code: "
              f"{same_choice}, identical texels {equal:.4f} (the gutters are filled differently now)")
    for name, result in results.items():
        print(tt.describe(name, result))
    print(f"covered pixels per held-out view: {results['new']['covered_pixels']}")
    for k, truth in enumerate(scene.truth):
        row = np.hstack([truth] + [result["renders"][k] for result in results.values()])
        cv2.imwrite(str(folder / f"side_by_side_{k}.png"), row)
    print(f"renders (truth | {' | '.join(results)}): {folder}/side_by_side_*.png")


def plane_photos(folder: Path, n_photos: int, width: int, height: int, extent):
    """Nadir-ish photos of the z = 0 plane over ``extent`` (x0, x1, y0, y1), a lawnmower grid."""
    from tests.synthetic.plane_scene import look_at, render_plane_photo

    from uw_addon.geometry.camera import Camera
    folder.mkdir(parents=True, exist_ok=True)
    x0, x1, y0, y1 = extent
    columns = int(np.ceil(np.sqrt(n_photos * (x1 - x0) / (y1 - y0))))
    rows = int(np.ceil(n_photos / columns))
    focal = 0.8 * width
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    altitude = 1.4 * (x1 - x0) / columns * focal / width  # neighbours overlap by about 60%
    cameras = []
    for k in range(n_photos):
        i, j = k % columns, k // columns
        centre = np.array([x0 + (i + 0.5) * (x1 - x0) / columns, y0 + (j + 0.5) * (y1 - y0) / rows, altitude])
        R, t = look_at(centre, centre * [1, 1, 0] + [0.05 * (k % 3 - 1), 0.05, 0])
        path = folder / f"photo_{k:03d}.jpg"
        if not path.is_file():  # drawn at a quarter of the size and enlarged: the cost is the same to texture
            small = render_plane_photo(K * [[0.25], [0.25], [1]], R, t, width // 4, height // 4)
            photo = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
            cv2.imwrite(str(path), photo, [cv2.IMWRITE_JPEG_QUALITY, 92])
        cameras.append(Camera(K, R, t, width, height, path.name, path))
    return cameras


def grid_mesh(faces: int, extent):
    x0, x1, y0, y1 = extent
    n = int(np.ceil(np.sqrt(faces / 2))) + 1
    xs, ys = np.linspace(x0, x1, n), np.linspace(y0, y1, n)
    gx, gy = np.meshgrid(xs, ys)
    # The seabed's gentle relief and 1 mm of noise: of a smooth grid xatlas makes one chart (the
    # chart area limit notwithstanding) and shrinks it onto one page. The noise makes xatlas' charting
    # slow here: 200k faces took 112 s (1 mm) and 137 s (5 mm) to unwrap at load 5-12; at 1M faces
    # with 5 mm it had not finished after 16 CPU minutes. In pieces of 40k faces, packed at 2048
    # (TextureOptions.unwrap_piece_faces, pack_resolution), 1M faces unwrapped in 61 s.
    from tests.synthetic import dense_truth as dt
    relief = dt.seabed_height(gx, gy) + 0.001 * np.random.default_rng(0).standard_normal(gx.shape)
    vertices = np.stack([gx.ravel(), gy.ravel(), relief.ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return vertices, np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


def large_child(args) -> None:
    """In a child process (its peak memory is the texturing's alone): texture and print JSON."""
    import resource

    from uw_addon.surface.texture import TextureOptions, texture_mesh
    width, height = (int(v) for v in args.photo_size.split("x"))
    extent = (-6.0, 6.0, -4.5, 4.5)
    cameras = plane_photos(Path(args.work) / "photos", args.photos, width, height, extent)
    vertices, faces = grid_mesh(args.faces, extent)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    started = time.perf_counter()
    textured = texture_mesh(vertices, faces, cameras, TextureOptions(page_size=args.page_size, max_pages=args.pages,
                                                                     match_photo_resolution=False))
    print(json.dumps({"faces": len(faces), "photos": len(cameras), "pages": len(textured.pages),
                      "seconds_total": time.perf_counter() - started, "peak_bytes_before": base,
                      "faces_without_photo": int((textured.face_camera < 0).sum()),
                      **{k: v for k, v in textured.figures.items() if k in ("seconds", "peak_bytes", "lsqr_iterations",
                                                                              "seam_edges", "candidate_views")}}))


def large(args) -> None:
    width, height = (int(v) for v in args.photo_size.split("x"))
    work = Path(args.work)
    print(f"large survey: {args.faces:,} faces, {args.photos} photos of {width}x{height}, "
          f"{args.pages} pages of {args.page_size}; making the photos (once, kept in {work / 'photos'})")
    # The photos first, in their own child (their temporaries stay out of the texturing's peak).
    subprocess.run([sys.executable, __file__, "--photos-only", "--work", str(work), "--photos", str(args.photos),
                    "--photo-size", args.photo_size], check=True)
    load = os.getloadavg()[0]
    child = subprocess.run([sys.executable, __file__, "--large-child", "--work", str(work), "--faces",
                            str(args.faces), "--photos", str(args.photos), "--photo-size", args.photo_size,
                            "--pages", str(args.pages), "--page-size", str(args.page_size)],
                           capture_output=True, text=True)
    if child.returncode != 0:
        print(child.stderr[-3000:])
        raise SystemExit(f"the large case failed (exit {child.returncode})")
    figures = json.loads(child.stdout.strip().splitlines()[-1])
    print(f"load average before {load:.1f}, after {os.getloadavg()[0]:.1f} (2 cores)")
    print(f"{figures['faces']:,} faces -> {figures['pages']} pages in {figures['seconds_total']:.0f} s; "
          f"faces without a photo {figures['faces_without_photo']}; seam edges {figures.get('seam_edges')}, "
          f"lsqr iterations {figures.get('lsqr_iterations')}")
    for step, seconds in figures["seconds"].items():
        peak = figures["peak_bytes"].get(step)
        print(f"  {step:10s} {seconds:8.1f} s   peak memory so far {peak / 2**30:5.2f} GiB" if peak else
              f"  {step:10s} {seconds:8.1f} s")
    peak = max(figures["peak_bytes"].values()) / 2**30
    print(f"target: 600 s and 6 GiB; here {figures['seconds_total']:.0f} s and {peak:.2f} GiB peak")


REAL_CASES = ("pool", "sceaux")


def trimmed_dense_mesh(workspace: Path):
    """(vertices, faces, vertex colours, cameras) of the workspace's dense Poisson mesh trimmed as
    the pipeline trims before texturing (uw_addon/surface/build.py's run_surface: the cocoon test
    against the fused points, with the undistorted model's cameras and photos)."""
    from uw_addon.geometry.camera import cameras_from_model
    from uw_addon.geometry.mesh import compact
    from uw_addon.io.colmap import read_model
    from uw_addon.io.ply import read_ply
    from uw_addon.surface.build import find_model, fused_cloud
    from uw_addon.trim.cocoon import TrimOptions, classify
    model_dir, images_dir, undistorted = find_model(workspace)
    cameras = cameras_from_model(read_model(model_dir), images_dir)
    mesh = read_ply(workspace / "dense-poisson.ply")
    points = read_ply(fused_cloud(workspace)).vertices
    faces = mesh.faces[:, :3]
    colours = mesh.colors[:, :3] if mesh.colors is not None else None
    trimmed = classify(mesh.vertices, faces, points, cameras, mesh.attributes.get("value"), TrimOptions())
    kept = faces[~trimmed.cocoon]
    colours = colours[np.unique(kept.ravel())] if colours is not None else None  # compact's order
    vertices, kept = compact(mesh.vertices, kept)
    print(f"  {model_dir.relative_to(workspace)} ({'undistorted' if undistorted else 'distorted'}): "
          f"{len(cameras)} cameras with photos in {images_dir.relative_to(workspace)}; dense Poisson mesh "
          f"{len(faces):,} faces, {int(trimmed.cocoon.sum()):,} trimmed, {len(kept):,} kept")
    return vertices, kept, colours, cameras, model_dir


def black_faces(textured) -> int:
    """Faces all of whose texels (those the face covers, and the one under its UV centroid) are
    pure black (0, 0, 0), read from the pages alone."""
    from uw_addon.geometry.raster import rasterise_page
    size = textured.pages[0].shape[0]
    uv_pixels = np.stack([textured.uvs[:, 0] * size, (1 - textured.uvs[:, 1]) * size], 1).astype(np.float64)
    lit = np.zeros(len(textured.faces), bool)
    for page_index, page in enumerate(textured.pages):
        on_page = np.flatnonzero(textured.face_page == page_index)
        face_id, _ = rasterise_page(uv_pixels, textured.faces[on_page], size)
        nonblack = page.reshape(-1, 3).any(axis=1)
        lit[on_page[np.unique(face_id[(face_id >= 0) & nonblack])]] = True
        centroid = uv_pixels[textured.faces[on_page]].mean(axis=1).astype(np.int64).clip(0, size - 1)
        lit[on_page[page[centroid[:, 1], centroid[:, 0]].any(axis=1)]] = True
    return int((~lit).sum())


def on_pages(textured):
    """(the textured mesh without the faces that are on no page, how many those were). xatlas
    leaves a few faces unpacked (page 0xFFFFFFFF); the code at ``BEFORE`` kept them in face_page,
    and its write_obj leaves them out of the OBJ."""
    import dataclasses
    kept = textured.face_page < len(textured.pages)
    if kept.all():
        return textured, 0
    return dataclasses.replace(textured, faces=textured.faces[kept], face_page=textured.face_page[kept],
                               face_camera=textured.face_camera[kept]), int((~kept).sum())


def render_obj(obj_path: Path, view, path: Path, width: int = 1000):
    """A Workbench render (TEXTURE colour, FLAT light: the pages as they are) of an OBJ from ``view``
    (tests.synthetic.views.between_view's (matrix, lens, width, height, names))."""
    import bpy
    from tests.synthetic.views import view_camera
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    # The OBJ holds the model's own coordinates: no axis conversion (the importer's default turns Y up).
    bpy.ops.wm.obj_import(filepath=str(obj_path), forward_axis="Y", up_axis="Z")
    corners = []
    for obj in scene.objects:
        if obj.type == "MESH":
            co = np.empty(3 * len(obj.data.vertices), np.float32)
            obj.data.vertices.foreach_get("co", co)
            corners += [co.reshape(-1, 3).min(axis=0), co.reshape(-1, 3).max(axis=0)]
    view_camera(scene, view, float(np.ptp(np.array(corners), axis=0).max()), width)
    scene.render.image_settings.color_mode = "RGB"
    scene.view_settings.view_transform = "Standard"
    scene.display.shading.light = "FLAT"
    scene.display.shading.color_type = "TEXTURE"
    scene.world = bpy.data.worlds.new("grey")
    scene.world.color = (0.2, 0.2, 0.2)  # a grey background: black faces stand out against it
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    return cv2.imread(str(path))


def real_data(args) -> None:
    from tests.synthetic import texture_truth as tt
    from tests.synthetic.views import between_view

    from uw_addon.io.colmap import read_model
    from uw_addon.surface.texture import TextureOptions, texture_mesh, write_obj
    before = load_before()
    if before is None:
        print(f"real data: git {BEFORE} is not in this checkout's history; skipped")
        return
    dense_work = Path(args.dense_work)
    for name in REAL_CASES:
        if args.only and name != args.only:
            continue
        workspace = dense_work / name
        if not (workspace / "dense-poisson.ply").is_file() or not (workspace / "dense" / "images").is_dir():
            print(f"{name}: {workspace} has no dense-poisson.ply or dense/images: make it with "
                  f"`python bench/bench_dense.py --skip-truth --only {name}` (or pass --dense-work); skipped")
            continue
        print(f"{name}: {workspace}")
        vertices, faces, colours, cameras, model_dir = trimmed_dense_mesh(workspace)
        folder = Path(args.work) / "real" / name
        seam_steps, renders = {}, {}
        view = between_view(read_model(model_dir))
        print(f"  viewpoint halfway between {view[4][0]} and {view[4][1]}")
        for variant in ("today", "new"):
            load = os.getloadavg()[0]
            started = time.perf_counter()
            if variant == "today":  # git 64c0289's own defaults (4 x 4096, as the pipeline's)
                textured = before.texture_mesh(vertices, faces, cameras, before.TextureOptions())
            else:
                textured = texture_mesh(vertices, faces, cameras, TextureOptions(), None, colours)
            seconds = time.perf_counter() - started
            without = int((textured.face_camera < 0).sum())
            textured, dropped = on_pages(textured)
            filled = getattr(textured, "faces_filled", 0)
            step = tt.seam_step(textured)
            seam_steps[variant] = step["seam_step"]
            notes = [f"{dropped} faces on no page (xatlas dropped them), left out"] if dropped else []
            if getattr(textured, "figures", None):
                notes.append(f"steps {({k: round(v) for k, v in textured.figures['seconds'].items()})}")
            print(f"  {variant:5s}: {len(textured.faces):,} faces on {len(textured.pages)} pages of "
                  f"{textured.pages[0].shape[0]}; without a photo {without:,} (filled {filled:,}, so "
                  f"{without - filled:,} unfilled); black faces (all texels 0,0,0) {black_faces(textured):,}; "
                  f"seam step {step['seam_step']:.2f} (median {step['seam_step_median']:.2f}, texel by texel "
                  f"{step['seam_texel_step']:.2f}) over {step['seam_edges']:,} seam edges; {seconds:.0f} s "
                  f"(load {load:.1f} before)" + "".join(f"; {note}" for note in notes))
            obj = write_obj(textured, folder / variant, "textured")
            del textured
            renders[variant] = render_obj(obj, view, folder / f"{variant}.png")
        print(f"  seam step new/today: {seam_steps['new'] / seam_steps['today']:.2f}")
        row = np.hstack([renders["today"], np.full((renders["today"].shape[0], 8, 3), 255, np.uint8),
                         renders["new"]])
        for text, x in ((f"today (git {BEFORE})", 10), ("new", renders["today"].shape[1] + 18)):
            cv2.putText(row, text, (x, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (255, 255, 255), 2, cv2.LINE_AA)
        path = Path(args.work) / f"{name}_today_new.png"
        cv2.imwrite(str(path), row)
        print(f"  renders today | new: {path}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-synthetic", action="store_true")
    parser.add_argument("--skip-large", action="store_true")
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--only", choices=REAL_CASES, help="real data: this dataset alone")
    parser.add_argument("--dense-work", default=str(ROOT / "bench" / "out" / "dense" / "work"),
                        help="bench_dense.py's reconstructed workspaces (one folder per dataset)")
    parser.add_argument("--faces", type=int, default=1_000_000)
    parser.add_argument("--photos", type=int, default=45)
    parser.add_argument("--photo-size", default="4000x3000")
    parser.add_argument("--pages", type=int, default=4)
    parser.add_argument("--page-size", type=int, default=8192)
    parser.add_argument("--work", default=str(ROOT / "bench" / "out" / "texture"))
    parser.add_argument("--large-child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--photos-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.photos_only:
        width, height = (int(v) for v in args.photo_size.split("x"))
        plane_photos(Path(args.work) / "photos", args.photos, width, height, (-6.0, 6.0, -4.5, 4.5))
        return 0
    if args.large_child:
        large_child(args)
        return 0
    if not args.skip_synthetic:
        folder = Path(args.work) / "synthetic"
        folder.mkdir(parents=True, exist_ok=True)
        synthetic(folder)
    if not args.skip_real:
        real_data(args)
    if not args.skip_large:
        large(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
