"""Benchmark: what each sparse quality buys once the dense stage carries the detail.

On the rendered dive survey of tests/synthetic/dense_truth.py (24 views with known cameras and a known
surface), each sparse quality (``--sparse-quality``: COLMAP's SIFT defaults, or native size
with twice the keypoints and matches) reconstructs the renders from scratch (real SfM, no
known poses); the model is aligned to the truth by a similarity on the camera centres
(Umeyama), and then the dense stage, Poisson and trimming run on its undistorted workspace.
Printed per quality: registered views, sparse points, seconds, camera-centre error (RMS, in
ground pixels and in % of the survey's size), rotation error, and the dense mesh's
precision / completeness / F at 4 ground pixels; then the ratio of "detail" to "colmap".

The renders are given to SfM as a camera would give them: JPEG (quality 95) with the EXIF
focal length (FocalLength 28 mm, FocalLengthIn35mmFilm 27, from which pycolmap 4.2 takes its
prior over the diagonals, 27 / 43.27 x 800 = 499 px, as its database shows; the truth 498 px). Without it COLMAP starts from 1.2 x 640 = 768 px,
54% off. The seabed's texture must not repeat inside the survey: with tests/synthetic/dense_truth.py's 3
repeats over 20 m the survey's 7 m sees one period, so photos of its two ends look alike, and SfM
linked them (24/24 registered at 0.63 px, yet a 178-degree rotation error and no similarity
fitting the true centres: RMS 2.2 m over a 7 m survey); this bench renders the scene with 1.

The renders are under 3200 px, where the presets differ only in their keypoint and match
limits. What the figures decided: docs/decisions/sparse-quality.md.

    .venv/bin/python bench/bench_sparse_quality.py [--qualities colmap,detail] [--dense-quality medium]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

import cv2  # noqa: E402,F401  (before pycolmap: uw_addon/deps.py)
import numpy as np  # noqa: E402

from tests.synthetic import dense_truth as dt  # noqa: E402
from uw_addon.dense.stage import DenseOptions, run_dense  # noqa: E402
from uw_addon.io.colmap import read_model  # noqa: E402
from uw_addon.io.ply import read_ply  # noqa: E402
from uw_addon.reconstruct.sfm import ReconstructOptions, run_reconstruct  # noqa: E402
from uw_addon.surface.meshing import MeshOptions, poisson_mesh  # noqa: E402


def umeyama(source, target):
    """Similarity (scale, R, t) with target ~ scale * R @ source + t, least squares."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    a, b = source - mu_s, target - mu_t
    u, d, vt = np.linalg.svd(b.T @ a / len(source))
    sign = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    rotation = u @ sign @ vt
    scale = np.trace(np.diag(d) @ sign) / a.var(0).sum()
    return scale, rotation, mu_t - scale * rotation @ mu_s


def pose_errors(model, truth, transform):
    """(RMS centre error in world units, median rotation error in degrees, registered names)."""
    scale, rotation, shift = transform
    true = {Path(c.name).stem: c for c in truth.cameras}
    centre_errors, angle_errors = [], []
    for image in model.images.values():
        camera = true.get(Path(image.name).stem)
        if camera is None:
            continue
        centre = scale * rotation @ image.center + shift
        centre_errors.append(np.linalg.norm(centre - (-camera.R.T @ camera.t)))
        # World-to-camera rotation in the truth's frame: R_est @ rotation^T.
        relative = (image.rotation @ rotation.T) @ camera.R.T
        angle_errors.append(np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1))))
    return float(np.sqrt(np.mean(np.square(centre_errors)))), float(np.median(angle_errors))


def photos_with_exif(truth, folder) -> Path:
    """The renders as JPEG photos with the EXIF focal length of the rendering camera."""
    from tests.synthetic.photo_files import exif_block, jpeg_with_exif
    folder.mkdir(parents=True, exist_ok=True)
    focal_35mm = int(round(dt.LENS_MM / dt.SENSOR_MM * 35))
    block = exif_block(make="Blender", model="survey camera", focal=(int(dt.LENS_MM), 1),
                       size=(dt.WIDTH, dt.HEIGHT), focal_35mm=focal_35mm)
    for camera in truth.cameras:
        image = cv2.imread(str(truth.images_dir / camera.name), cv2.IMREAD_COLOR)
        (folder / (Path(camera.name).stem + ".jpg")).write_bytes(jpeg_with_exif(image, block))
    return folder


def run_quality(quality, truth, photos, work, dense_quality):
    workspace = work / f"ws-{quality}"
    started = time.perf_counter()
    result = run_reconstruct(photos, workspace, ReconstructOptions.for_quality(quality))
    sfm_seconds = time.perf_counter() - started
    model = read_model(workspace / "sparse" / "0")
    true = {Path(c.name).stem: -c.R.T @ c.t for c in truth.cameras}
    names = [im.name for im in model.images.values() if Path(im.name).stem in true]
    estimated = np.array([im.center for im in model.images.values() if Path(im.name).stem in true])
    target = np.array([true[Path(n).stem] for n in names])
    transform = umeyama(estimated, target)
    centre_rms, angle = pose_errors(model, truth, transform)
    started = time.perf_counter()
    dense = run_dense(workspace / "dense", DenseOptions(quality=dense_quality))
    dense_seconds = time.perf_counter() - started
    fused = read_ply(workspace / "dense" / "fused.ply")
    scale, rotation, shift = transform
    points = scale * fused.vertices @ rotation.T + shift
    normals = fused.normals @ rotation.T
    mesh = read_ply(poisson_mesh(points, normals, fused.colors, work / f"mesh-{quality}.ply", MeshOptions()))
    scores = dt.mesh_scores(mesh, points, truth)["trimmed"]
    survey_size = float(np.ptp(target, axis=0).max())
    return {"quality": quality, "registered": f"{result.registered}/{len(truth.cameras)}",
            "points": result.points, "sfm_seconds": round(sfm_seconds, 1), "rms_px": round(result.rms_after, 3),
            "centre_error_ground_px": round(centre_rms / truth.ground_px, 2),
            "centre_error_pct_of_survey": round(100 * centre_rms / survey_size, 4),
            "rotation_error_deg": round(angle, 4), "fused_points": dense.fused_points,
            "dense_seconds": round(dense_seconds, 1),
            "dense_precision": round(scores["precision"], 3), "dense_completeness": round(scores["completeness"], 3),
            "dense_f": round(scores["f_score"], 3)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--qualities", default="colmap,detail")
    parser.add_argument("--dense-quality", default="medium")
    args = parser.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench_sparse_"))
    try:
        truth = dt.make_scene(work / "scene", seabed_repeats=1)  # a texture that does not repeat in view
        photos = photos_with_exif(truth, work / "photos")
        rows = []
        for quality in args.qualities.split(","):
            rows.append(run_quality(quality, truth, photos, work, args.dense_quality))
            print(json.dumps(rows[-1]), flush=True)
        by = {row["quality"]: row for row in rows}
        if {"colmap", "detail"} <= set(by):
            c, d = by["colmap"], by["detail"]
            print(f"detail / colmap: SfM time x{d['sfm_seconds'] / c['sfm_seconds']:.2f}, points "
                  f"x{d['points'] / max(c['points'], 1):.2f}, centre error x"
                  f"{d['centre_error_ground_px'] / max(c['centre_error_ground_px'], 1e-9):.2f}, dense F "
                  f"{c['dense_f']:.3f} -> {d['dense_f']:.3f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
