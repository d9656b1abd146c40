"""Ground truth for the dense-surface stage (tests/synthetic/dense_truth.py): the synthetic survey's
cameras are right, the scorer gives known answers, today's sparse mesh is scored as the
baseline, and the dense stage (uw_addon.dense) is held to the truth.

pytest -s prints the figures; they are also recorded with ``record_property``.
"""

import numpy as np
import pytest

from tests.synthetic import dense_truth as dt
from uw_addon.dense.stage import DenseOptions, run_dense

TOLERANCE_PX = 4.0


@pytest.fixture(scope="session")
def dense_scene(tmp_path_factory):
    """The rendered survey and its COLMAP workspace, built once per session (about a minute)."""
    import pycolmap
    pycolmap.logging.minloglevel = 2  # COLMAP's per-image log lines would drown pytest -s
    return dt.make_scene(tmp_path_factory.mktemp("dense_truth"))


def _print(label, scores):
    print(f"\n{label}: F {scores['f_score']:.3f}  precision {scores['precision']:.3f}  "
          f"completeness {scores['completeness']:.3f}  median error "
          f"{scores['median_error_ground_px']:.2f} ground px  (tolerance {TOLERANCE_PX:g} px = "
          f"{scores['tolerance_world'] * 1000:.1f} mm; {scores['predicted_samples']} predicted samples)")


# ----------------------------------------------------------------------------- (a) the scene itself

def test_scene_has_relief_and_overlap(dense_scene, record_property):
    truth = dense_scene
    print(f"\nscene: {len(truth.cameras)} views {dt.WIDTH}x{dt.HEIGHT}, generated in "
          + ", ".join(f"{k} {v:.1f} s" for k, v in truth.seconds.items())
          + f"; {truth.sparse_points} sparse points from {truth.pairs} matched pairs; ground pixel "
          f"{truth.ground_px * 1000:.2f} mm; {len(truth.samples)} true samples, "
          f"{truth.visible.mean():.0%} seen by >= 2 views")
    record_property("scene_seconds", truth.seconds)
    assert 20 <= len(truth.cameras) <= 30
    assert (truth.depths > 0).all(), "every pixel sees the scene (no background)"
    # The objects stand 30-50 % of the view's depth off the seabed: the nearest object
    # pixels against the median seabed depth, in the views where objects fill > 5 %.
    relief = [1 - np.percentile(depth[mask], 1) / np.median(depth[~mask])
              for depth, mask in zip(truth.depths, truth.object_masks) if mask.mean() > 0.05]
    print(f"relief: {np.min(relief):.2f} to {np.max(relief):.2f} of the depth, median {np.median(relief):.2f}")
    assert 0.3 <= np.max(relief) <= 0.6 and np.median(relief) >= 0.25
    assert truth.object_masks.mean() > 0.1
    assert truth.sparse_points > 2000  # the time it took is bench/bench_dense.py's figure


def test_colmap_cameras_project_like_blender(dense_scene):
    """The true mesh's vertices, projected through the COLMAP model that was written
    (read back by pycolmap), land where Blender's world_to_camera_view puts them, to a
    small fraction of a pixel; the undistorted model holds the same cameras; and the Z
    pass agrees with the projected depth of the vertices that are not hidden."""
    import bpy
    import pycolmap
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Matrix, Vector
    truth = dense_scene
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = dt.WIDTH, dt.HEIGHT
    scene.render.resolution_percentage = 100
    data = bpy.data.cameras.new("check")
    data.lens, data.sensor_width, data.sensor_fit = dt.LENS_MM, dt.SENSOR_MM, "HORIZONTAL"
    camera = bpy.data.objects.new("check", data)
    scene.collection.objects.link(camera)
    sparse = pycolmap.Reconstruction(truth.workspace / "sparse" / "0")
    undistorted = pycolmap.Reconstruction(truth.dense_dir / "sparse")
    by_name = {image.name: image for image in sparse.images.values()}
    rng = np.random.default_rng(3)
    worst, worst_depth, depth_errors = 0.0, 0.0, []
    for view, truth_camera in enumerate(truth.cameras):
        image = by_name[truth_camera.name]
        pose = image.cam_from_world()
        cam_points = truth.vertices @ pose.rotation.matrix().T + pose.translation
        pixels = sparse.cameras[image.camera_id].img_from_cam(cam_points, check_cheirality=False)
        inside = np.flatnonzero((cam_points[:, 2] > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] < dt.WIDTH)
                                & (pixels[:, 1] >= 0) & (pixels[:, 1] < dt.HEIGHT))
        chosen = rng.choice(inside, size=min(400, len(inside)), replace=False)
        camera.matrix_world = Matrix(truth_camera.blender_matrix.tolist())
        bpy.context.view_layer.update()
        blender = np.array([world_to_camera_view(scene, camera, Vector(truth.vertices[i]))[:] for i in chosen])
        blender_pixels = np.stack([blender[:, 0] * dt.WIDTH, (1 - blender[:, 1]) * dt.HEIGHT], axis=1)
        worst = max(worst, np.abs(blender_pixels - pixels[chosen]).max())
        worst_depth = max(worst_depth, np.abs(blender[:, 2] - cam_points[chosen, 2]).max())
        # The Z pass at those pixels: equal to the vertex's depth where the vertex is visible.
        u, v = pixels[chosen].astype(int).T
        relative = truth.depths[view][v, u] / cam_points[chosen, 2] - 1
        depth_errors.append(relative[relative > -0.02])  # more than 2 % nearer: hidden behind something
        other = undistorted.images[[i for i, im in undistorted.images.items() if im.name == image.name][0]]
        assert np.allclose(undistorted.cameras[other.camera_id].params, sparse.cameras[image.camera_id].params)
        assert np.allclose(other.cam_from_world().matrix(), pose.matrix())
    depth_errors = np.abs(np.concatenate(depth_errors))
    print(f"\nCOLMAP vs Blender projection: worst {worst:.2e} px, depth {worst_depth:.2e}; Z pass vs "
          f"vertex depth: median {np.median(depth_errors):.1e}, 95th percentile "
          f"{np.percentile(depth_errors, 95):.1e} relative")
    assert worst < 1e-3
    assert worst_depth < 1e-5
    assert np.median(depth_errors) < 2e-3
    assert np.percentile(depth_errors, 90) < 1e-2
    K = truth.cameras[0].K
    assert sparse.cameras[1].model.name == "PINHOLE"
    assert np.allclose(sparse.cameras[1].params, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


# ----------------------------------------------------------------------------- (b) the scorer

def test_scorer_true_mesh_scores_one(dense_scene):
    scores = dt.surface_scores(dense_scene.vertices, dense_scene.faces, dense_scene, TOLERANCE_PX)
    _print("true mesh", scores)
    assert scores["precision"] > 0.995 and scores["completeness"] > 0.995
    assert scores["median_error_ground_px"] < 0.1


def test_scorer_true_points_score_one(dense_scene):
    """A point cloud (no faces) is scored by its points: the true samples themselves."""
    truth = dense_scene
    scores = dt.surface_scores(truth.samples[::2], None, truth, TOLERANCE_PX)
    assert scores["f_score"] > 0.995


def test_scorer_surface_moved_two_tolerances_scores_zero(dense_scene):
    """Every vertex moved 2 tolerances along its normal: nearly nothing within tolerance.
    Not exactly nothing: where an object meets the seabed, the moved surface passes
    within a tolerance of the other one (measured: about 5 % of the samples)."""
    truth = dense_scene
    moved = dt.offset_along_normals(truth.vertices, truth.faces, 2 * TOLERANCE_PX * truth.ground_px)
    scores = dt.surface_scores(moved, truth.faces, truth, TOLERANCE_PX)
    _print("true mesh moved 2 tolerances along its normals", scores)
    assert scores["f_score"] < 0.10
    assert 0.95 < scores["median_error_ground_px"] / (2 * TOLERANCE_PX) < 1.05


def test_scorer_half_the_surface_is_half_complete(dense_scene):
    """The true faces left of the median x of the visible samples: completeness 0.5."""
    truth = dense_scene
    middle = np.median(truth.samples[truth.visible, 0])
    half = truth.faces[truth.vertices[truth.faces].mean(axis=1)[:, 0] < middle]
    scores = dt.surface_scores(truth.vertices, half, truth, TOLERANCE_PX)
    _print("left half of the true mesh", scores)
    assert abs(scores["completeness"] - 0.5) < 0.03
    assert scores["precision"] > 0.995


def test_depth_errors_known_answers(dense_scene):
    true = dense_scene.depths[0]
    same = dt.depth_errors(true, true)
    assert same["median_relative_error"] == 0 and same["fill"] == 1
    assert abs(dt.depth_errors(true * 1.01, true)["median_relative_error"] - 0.01) < 1e-6
    holes = true.copy()
    holes[:, : true.shape[1] // 2] = 0
    assert abs(dt.depth_errors(holes, true)["fill"] - 0.5) < 1e-9
    mask = dense_scene.object_masks[0]
    assert dt.depth_errors(np.where(mask, true, 0), true, mask)["fill"] == 1


def test_colmap_array_reader(tmp_path):
    """COLMAP's layout (mvs/mat.h): ``W&H&C&`` then float32 planar, each plane row-major."""
    width, height, channels = 3, 2, 2
    planes = np.arange(width * height * channels, dtype="<f4").reshape(channels, height, width)
    path = tmp_path / "x.geometric.bin"
    path.write_bytes(f"{width}&{height}&{channels}&".encode() + planes.tobytes())
    array = dt.read_colmap_array(path)
    assert array.shape == (height, width, channels)
    assert array[1, 2, 0] == planes[0, 1, 2] and array[0, 1, 1] == planes[1, 0, 1]
    path.write_bytes(b"3&2&1&" + planes[0].tobytes())
    assert np.array_equal(dt.read_colmap_array(path), planes[0])
    dt.write_colmap_array(path, np.moveaxis(planes, 0, -1))
    assert np.array_equal(dt.read_colmap_array(path), np.moveaxis(planes, 0, -1))


def test_depth_map_scoring_on_true_maps(dense_scene, tmp_path):
    """The dense test's depth path (COLMAP layout on disk, pooling, resampling to a
    smaller map) on the true maps: no error, full fill; half the views empty: half fill."""
    truth = dense_scene
    folder = tmp_path / "stereo" / "depth_maps"
    folder.mkdir(parents=True)
    for camera, depth in zip(truth.cameras, truth.depths):
        dt.write_colmap_array(folder / f"{camera.name}.geometric.bin", depth)
    scores = dt.dense_depth_scores(truth, tmp_path)
    assert all(s["median_relative_error"] == 0 and s["fill"] == 1 for s in scores.values())
    for k, (camera, depth) in enumerate(zip(truth.cameras, truth.depths)):
        small = depth[::2, ::2] * (1.004 if k % 2 else 0.0)  # half-size maps, as a downscaled run writes
        dt.write_colmap_array(folder / f"{camera.name}.geometric.bin", small)
    scores = dt.dense_depth_scores(truth, tmp_path)
    assert abs(scores["objects"]["median_relative_error"] - 0.004) < 1e-5
    assert abs(scores["all"]["fill"] - 0.5) < 1e-9


# ----------------------------------------------------------------------------- (c) today's sparse mesh

@pytest.fixture(scope="session")
def sparse_scores(dense_scene, tmp_path_factory):
    return dt.sparse_baseline(dense_scene, tmp_path_factory.mktemp("sparse_mesh"), TOLERANCE_PX)


def test_sparse_baseline_is_scored(sparse_scores, record_property):
    for label, scores in sparse_scores.items():
        _print(f"sparse baseline ({label})", scores)
        record_property(f"sparse_{label}", {k: round(v, 4) if isinstance(v, float) else v
                                            for k, v in scores.items()})
    trimmed = sparse_scores["trimmed"]
    assert 0.0 < trimmed["f_score"] <= 1.0
    # the sparse points are real triangulations at the true poses: mostly on the surface
    assert sparse_scores["points"]["precision"] > 0.8


# ----------------------------------------------------------------------------- (d) the dense stage

def test_dense_stage_against_the_truth(dense_scene, sparse_scores, tmp_path, record_property):
    """Depth maps within 1 % (median, object pixels), filling most of them; the fused points'
    Poisson mesh, trimmed as the pipeline trims, far better than the sparse mesh at 4 ground px."""
    truth = dense_scene
    result = run_dense(truth.dense_dir, DenseOptions(quality="medium"))
    print(f"\ndense stage: {result}")
    depth = dt.dense_depth_scores(truth)
    for label, scores in depth.items():
        print(f"depth maps, {label} pixels: median relative error {scores['median_relative_error']:.4f}, "
              f"fill {scores['fill']:.1%}")
    objects = depth["objects"]
    dense = dt.dense_mesh_scores(truth, tmp_path, TOLERANCE_PX)
    for label, scores in dense.items():
        _print(f"dense ({label})", scores)
        _print(f"  beside sparse ({label})", sparse_scores[label])
        record_property(f"dense_{label}", {k: round(v, 4) if isinstance(v, float) else v
                                           for k, v in scores.items()})
    record_property("dense_depth", depth)
    assert objects["median_relative_error"] <= 0.01
    # Issue 11's targets: fill >= 0.80 and F >= 0.90 (measured on 2026-12-18: 0.826 and 0.907).
    assert objects["fill"] >= 0.80
    assert dense["trimmed"]["f_score"] >= 0.90
    # The sparse mesh is not repeatable (SfM and Poisson): its F came out 0.665 and 0.772 in two runs of
    # this test, a spread of 0.11; the gain of 0.15 the dense stage was measured to give, less that spread.
    assert dense["trimmed"]["f_score"] > sparse_scores["trimmed"]["f_score"] + 0.15 - 0.11
