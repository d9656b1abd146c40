"""Issues 5 and 13, the core: cocoon classification against synthetic ground truths (real Poisson)."""

import numpy as np
import pytest
from tests.synthetic import trim_scene as ts
from tests.synthetic.trim_scene import grid, seam_split_model

from uw_addon import trim
from uw_addon.geometry.camera import Camera, intrinsics
from uw_addon.geometry.mesh import face_geometry
from uw_addon.progress import Cancelled, Progress


@pytest.mark.slow
def test_the_synthetic_poisson_mesh_has_a_real_cocoon(survey):
    # Guards the reference itself: a bench without a cocoon would prove nothing.
    areas = face_geometry(survey.vertices, survey.triangles).areas
    cocoon_area = areas[survey.truth_cocoon].sum() / areas.sum()
    assert 0.3 < cocoon_area < 0.8
    assert survey.truth_distance.max() > 2.0  # metres away from anything surveyed


@pytest.mark.slow
@pytest.mark.parametrize("which", ["survey", "noisy_survey"])
def test_removed_faces_match_the_true_cocoon(which, request):
    scene = request.getfixturevalue(which)
    result = trim.classify(scene.vertices, scene.triangles, scene.points, scene.cameras,
                           scene.density)
    assert result.mode == "points+cameras" and not result.warnings
    precision, recall, kept = ts.area_scores(scene.truth_cocoon, result.cocoon, result.area)
    assert precision >= 0.97, precision
    assert recall >= 0.97, recall
    assert kept >= 0.99, kept


def test_points_alone_keep_the_surface(survey):
    result = trim.classify(survey.vertices, survey.triangles, survey.points)
    assert result.mode == "points"
    precision, recall, kept = ts.area_scores(survey.truth_cocoon, result.cocoon, result.area)
    assert precision >= 0.97 and kept >= 0.99
    assert recall >= 0.9, recall


@pytest.mark.parametrize("with_cameras", [False, True])
def test_sheets_between_hull_and_seabed_go_with_points_alone(sheets_survey, with_cameras):
    """Issue 13: Poisson bridges a hull standing over a gap with the seabed by sheets, and
    hangs a curtain from the surveyed rim. Judged by each face's whole area against the
    true surfaces, points alone must remove them as well as points and cameras (the
    centroid rule with a ring grown back left 12% of the spurious area: recall 0.88)."""
    scene = sheets_survey
    result = trim.classify(scene.vertices, scene.triangles, scene.points,
                           scene.cameras if with_cameras else None)
    assert result.mode == ("points+cameras" if with_cameras else "points") and not result.warnings
    precision, recall, kept = ts.area_scores(scene.truth_cocoon, result.cocoon, result.area)
    assert precision >= 0.98, precision
    assert recall >= 0.98, recall
    again = trim.classify(scene.vertices, scene.triangles[~result.cocoon], scene.points,
                          scene.cameras if with_cameras else None)
    assert again.faces_removed == 0


def test_second_run_removes_nothing(survey):
    first = trim.classify(survey.vertices, survey.triangles, survey.points, survey.cameras,
                          survey.density)
    assert first.faces_removed > 0
    kept = survey.triangles[~first.cocoon]
    second = trim.classify(survey.vertices, kept, survey.points, survey.cameras, survey.density)
    assert second.faces_removed == 0


def test_geometric_second_run_removes_nothing_on_the_first_runs_scale(survey):
    """Without points the thresholds are relative to the mesh's own faces, which the first run
    changes; measured again they would move (and mark more). The first run's scale is kept."""
    first = trim.classify(survey.vertices, survey.triangles, density=survey.density)
    assert first.mode == "geometric" and first.faces_removed > 0
    assert set(first.reference) == {"median_edge", "density_median", "density_mad"}
    kept = survey.triangles[~first.cocoon]
    remeasured = trim.classify(survey.vertices, kept, density=survey.density)
    assert remeasured.faces_removed > 0  # what the kept scale is for
    second = trim.classify(survey.vertices, kept, density=survey.density, reference=first.reference)
    assert second.faces_removed == 0


def test_geometric_mode_keeps_a_stretched_wall_and_trims_a_stretched_border():
    """Issue 13: without points, long faces are not enough. A plateau on a plane whose
    walls are single rows of long faces (enclosed by ordinary faces: real surface, and
    taking them off would open a hole) is kept; a flap of long faces on the mesh's open
    border goes. The old rule (longest edge above 4x the median, grown back up to 8x)
    cut the walls."""
    n = 30
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    plateau = (np.abs(x - 14.5) < 5) & (np.abs(y - 14.5) < 5)
    vertices = np.c_[x.ravel(), y.ravel(), np.where(plateau, 15.0, 0.0).ravel()]
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    triangles = np.concatenate([np.stack([i, i + 1, i + n + 1], -1).reshape(-1, 3),
                                np.stack([i, i + n + 1, i + n], -1).reshape(-1, 3)])
    # A flap along the border y = 0: each border edge joined to a far vertex below it.
    far = len(vertices) + np.arange(n)
    vertices = np.vstack([vertices, np.c_[np.arange(n, dtype=float), np.full(n, -20.0), np.zeros(n)]])
    row = np.arange(n - 1)
    flap = np.concatenate([np.stack([row, far[:-1], row + 1], 1), np.stack([row + 1, far[:-1], far[1:]], 1)])
    triangles = np.vstack([triangles, flap])
    z = vertices[triangles, 2]
    wall = z.max(axis=1) - z.min(axis=1) > 1
    assert wall.sum() > 60
    result = trim.classify(vertices, triangles)
    assert result.mode == "geometric"
    assert not result.cocoon[wall].any()          # the walls stay: no hole
    assert result.cocoon[-len(flap):].all()        # the flap on the border goes
    assert result.cocoon.sum() == len(flap)


def test_a_gap_in_the_points_over_the_surface_is_not_cut_out():
    """A small patch of surface the points missed (enclosed by surface, nowhere far) is a
    gap in the cloud, not a cocoon: no hole is cut there, in points or geometric mode;
    one reaching far goes. The old code kept the points-mode gap only through the ring of
    faces it grew back (which also kept the sheets' fringes), and cut the low-density
    patch out in geometric mode."""
    vertices, triangles = grid(61, size=3.0)           # 5 cm faces
    rng = np.random.default_rng(4)
    points = np.c_[rng.random((40_000, 2)) * 3.0, np.zeros(40_000)]  # 1.5 cm spacing
    gap = np.hypot(points[:, 0] - 1.5, points[:, 1] - 1.5) < 0.1
    options = trim.TrimOptions(far_spacing=2.0, certain_spacing=8.0)
    centre = np.hypot(*(vertices[triangles].mean(axis=1)[:, :2] - 1.5).T) < 0.05
    kept = trim.classify(vertices, triangles, points[~gap], options=options)
    assert kept.score[centre].min() > 2.0 and not kept.cocoon.any()
    no_holes = trim.TrimOptions(far_spacing=2.0, certain_spacing=8.0, min_hole_fraction=0)
    control = trim.classify(vertices, triangles, points[~gap], options=no_holes)
    assert control.cocoon[centre].all()
    reaching_far = trim.TrimOptions(far_spacing=2.0, certain_spacing=3.0)
    far = trim.classify(vertices, triangles, points[~gap], options=reaching_far)
    assert far.cocoon[centre].all()
    # Geometric mode: a low-density patch in the middle of the surface stays too.
    density = np.ones(len(vertices)) + 0.01 * rng.random(len(vertices))
    density[np.hypot(vertices[:, 0] - 1.5, vertices[:, 1] - 1.5) < 0.2] = 0.5
    geometric = trim.classify(vertices, triangles, density=density)
    assert geometric.mode == "geometric" and not geometric.cocoon.any()


def test_geometric_density_without_spread_marks_nothing_by_density():
    """Quantised density (more than half the values equal): a zero MAD must not turn
    'below the median' into 'low'."""
    x, y = np.meshgrid(np.arange(40.0), np.arange(40.0))
    vertices = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    i = np.arange(39)[:, None] * 40 + np.arange(39)[None, :]
    triangles = np.concatenate([np.stack([i, i + 1, i + 41], -1).reshape(-1, 3),
                                np.stack([i, i + 41, i + 40], -1).reshape(-1, 3)])
    density = np.ones(len(vertices))
    density[: len(vertices) // 3] = 0.999
    result = trim.classify(vertices, triangles, density=density)
    assert result.reference["density_mad"] == 0
    assert result.faces_removed == 0


def test_no_point_cloud_uses_geometry_and_says_so(survey):
    result = trim.classify(survey.vertices, survey.triangles, None, density=survey.density)
    assert result.mode == "geometric"
    assert any("geometric criteria only" in w for w in result.warnings)
    precision, recall, _ = ts.area_scores(survey.truth_cocoon, result.cocoon, result.area)
    # Weaker than with points, but it still finds the big extrapolated faces.
    assert precision > 0.9 and recall > 0.9


def test_points_far_from_the_mesh_warn_and_mark_nothing(survey):
    elsewhere = survey.points + np.array([100.0, 0.0, 0.0])
    result = trim.classify(survey.vertices, survey.triangles, elsewhere, survey.cameras)
    assert not result.cocoon.any()
    assert any("do not belong together" in w for w in result.warnings)


def test_empty_mesh():
    result = trim.classify(np.zeros((0, 3)), np.zeros((0, 3), int), np.random.rand(10, 3))
    assert len(result.cocoon) == 0 and result.faces_removed == 0
    assert result.area_removed_fraction == 0.0
    assert "no faces" in result.warnings[0]


def test_non_manifold_mesh_is_classified():
    # A sampled plane, plus a fin of three faces on one edge rising 1 m (non-manifold),
    # plus a duplicated face: the fin is far from the points, the plane is not.
    vertices, triangles = grid(21)
    points = np.random.default_rng(0).random((4000, 3)) * [1, 1, 0]
    fin_base = [210, 211]  # two neighbouring vertices in the middle row
    top = len(vertices)
    vertices = np.vstack([vertices, [[0.5, 0.5, 1.0], [0.5, 0.4, 0.9], [0.55, 0.6, 0.8]]])
    fins = np.array([[fin_base[0], fin_base[1], top], [fin_base[0], fin_base[1], top + 1],
                     [fin_base[0], fin_base[1], top + 2]])
    triangles = np.vstack([triangles, fins, triangles[:1]])
    result = trim.classify(vertices, triangles, points)
    plane = len(triangles) - 4
    assert not result.cocoon[:plane].any()
    assert not result.cocoon[-1]  # the duplicate of a surface face stays
    assert result.cocoon[plane:plane + 3].all()


def test_camera_support_sees_the_surface_and_through_free_space():
    # Independent geometry: a plane z=0 sampled by points, three cameras 2 m above.
    rng = np.random.default_rng(1)
    points = np.c_[rng.random((20000, 2)) * 4 - 2, np.zeros(20000)]
    R = np.tile(np.diag([1.0, -1.0, -1.0]), (3, 1, 1))
    centres = np.array([[-0.3, 0, 2.0], [0.0, 0.2, 2.0], [0.3, 0, 2.0]])
    t = -np.einsum("nij,nj->ni", R, centres)
    cameras = [Camera(intrinsics(500, 500, 320, 240), r, tt, 640, 480) for r, tt in zip(R, t)]
    queries = np.array([[0.1, 0.1, 0.0],    # on the observed surface
                        [0.1, 0.1, 1.0],    # in the water between cameras and seabed
                        [0.1, 0.1, -1.0],   # below the seabed: hidden
                        [30.0, 0.0, 0.0]])  # outside every image
    seen, through = trim.camera_support(queries, np.full(4, 0.02), points, cameras)
    assert seen.tolist() == [3, 0, 0, 0]
    assert through.tolist() == [0, 3, 0, 0]


def test_largest_piece_and_long_faces():
    big_v, big_t = grid(11)
    small_v, small_t = grid(3, size=0.2, z=5.0)
    vertices = np.vstack([big_v, small_v])
    triangles = np.vstack([big_t, small_t + len(big_v)])
    keep = trim.largest_piece(vertices, triangles)
    assert keep[:len(big_t)].all() and not keep[len(big_t):].any()
    # The big grid's edges are 0.1 (diagonals 0.141); the small one's 0.1 too.
    assert not trim.long_faces(vertices, triangles, 0.15).any()
    assert trim.long_faces(vertices, triangles, 0.12).sum() == len(triangles)


def test_pieces_are_connected_by_position_across_uv_seams():
    vertices, triangles, square = seam_split_model()
    assert len(vertices) > 21 * 21 + 2 * 9  # the seams' vertices are duplicated
    keep = trim.largest_piece(vertices, triangles)
    assert keep[:square].all() and not keep[square:].any()  # the whole square, not one chart
    # The cocoon test's rings and loose pieces go by position too: on this flat regular
    # mesh nothing is cocoon: not the tiny chart, nor the islands (4% of the square's area).
    result = trim.classify(vertices, triangles)
    assert result.mode == "geometric" and not result.cocoon.any(), np.flatnonzero(result.cocoon)


def test_weld_positions_joins_copies_and_keeps_neighbours_apart():
    from uw_addon.geometry.mesh import weld_positions
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 1e-3, 0], [1, 1e-9, 0], [0, 1, 0]], float)
    assert weld_positions(vertices).tolist() == [0, 1, 0, 3, 1, 5]
    assert weld_positions(np.zeros((3, 3))).tolist() == [0, 0, 0]
    assert weld_positions(np.zeros((0, 3))).tolist() == []


def test_cancel_stops_classification(survey):
    progress = Progress()
    progress.cancel()
    with pytest.raises(Cancelled):
        trim.classify(survey.vertices, survey.triangles, survey.points, progress=progress)


def test_progress_advances(survey):
    seen = []
    trim.classify(survey.vertices, survey.triangles, survey.points, survey.cameras,
                  progress=Progress(lambda f, m: seen.append(f)))
    assert len(seen) >= 5 and seen == sorted(seen) and seen[-1] == 1.0
