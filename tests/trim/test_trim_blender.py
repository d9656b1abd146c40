"""Issue 5, the Blender side: finding the data, preview, apply (undoable), CLI, bad input."""

import numpy as np
import pytest
from tests.synthetic import trim_scene as ts
from tests.helpers import last_json, run_cli

from uw_addon.blender import trim as blender_trim
from uw_addon.geometry.mesh import face_geometry


def face_attribute(mesh, name, dtype=bool):
    values = np.zeros(len(mesh.polygons), dtype)
    mesh.attributes[name].data.foreach_get("value", values)
    return values


@pytest.mark.slow
def test_gather_finds_the_fused_cloud_and_the_cameras(empty_blend, survey):
    bpy = empty_blend
    mesh = ts.blender_scene(bpy, survey)
    sparse = bpy.data.objects["survey_points"]
    fused_mesh = sparse.data.copy()
    fused = bpy.data.objects.new("survey dense fused", fused_mesh)
    fused["uw_role"] = "points"
    fused.location = (0.0, 0.0, 0.5)  # world space counts, not the mesh's own
    bpy.data.collections["survey"].objects.link(fused)
    # Another reconstruction's cloud must not be picked.
    other = bpy.data.collections.new("other")
    other["uw_source"] = "/data/other"
    bpy.context.scene.collection.children.link(other)
    stranger = bpy.data.objects.new("other fused", sparse.data.copy())
    stranger["uw_role"] = "points"
    other.objects.link(stranger)
    bpy.context.view_layer.update()
    data = blender_trim.gather(mesh)
    assert data.points_name == "survey dense fused"
    np.testing.assert_allclose(data.points, survey.points + [0, 0, 0.5], atol=1e-5)
    assert len(data.cameras) == len(survey.cameras)
    assert data.density is not None and len(data.density) == len(survey.vertices)


def test_camera_intrinsics_match_blenders_own_projection(empty_blend):
    # Blender's world_to_camera_view is the independent reference for lens/shift/sensor fit.
    bpy = empty_blend
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector
    angle = 0.3
    R = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    cam = ts.blender_camera(bpy, "cam", R, np.array([0.2, -0.1, 3.0]), 700.0, 800, 600)
    cam.data.shift_x, cam.data.shift_y = 0.05, -0.03
    bpy.context.scene.collection.objects.link(cam)
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = 800, 600
    bpy.context.view_layer.update()
    cameras = blender_trim.cameras_from_objects([cam])
    world = np.array([[0.3, 0.2, 0.1], [-0.5, 0.4, -0.2], [0.0, -0.6, 0.3]])
    pixels, _ = cameras[0].project(world)
    for p, (uu, vv) in zip(world, pixels):
        ndc = world_to_camera_view(scene, cam, Vector(p))
        assert ndc.z > 0
        assert uu == pytest.approx(ndc.x * 800, abs=1e-3)
        assert vv == pytest.approx((1 - ndc.y) * 600, abs=1e-3)


def test_preview_then_apply_in_object_mode(empty_blend, survey):
    bpy = empty_blend
    mesh = ts.blender_scene(bpy, survey)
    mesh.data.uv_layers.new(name="UVMap")
    before = len(mesh.data.polygons)
    assert bpy.ops.uw.trim_preview() == {"FINISHED"}
    marked = face_attribute(mesh.data, blender_trim.PREVIEW_ATTRIBUTE)
    selected = np.zeros(before, bool)
    mesh.data.polygons.foreach_get("select", selected)
    assert (selected == marked).all()
    # Against the truth: what the preview marks is the cocoon (area-weighted).
    areas = face_geometry(survey.vertices, survey.triangles).areas
    precision, recall, kept = ts.area_scores(survey.truth_cocoon, marked, areas)
    assert precision >= 0.97 and recall >= 0.95 and kept >= 0.99
    assert len(mesh.data.polygons) == before  # a preview deletes nothing

    assert bpy.ops.uw.trim_apply() == {"FINISHED"}
    after = len(mesh.data.polygons)
    assert after == before - marked.sum()
    assert "UVMap" in mesh.data.uv_layers and "density" in mesh.data.attributes
    # The labels went with the faces: nothing stale is left for a second apply.
    assert blender_trim.PREVIEW_ATTRIBUTE not in mesh.data.attributes
    assert blender_trim.SCORE_ATTRIBUTE not in mesh.data.attributes
    # Running it again (a fresh classification) removes nothing.
    assert bpy.ops.uw.trim_apply() == {"FINISHED"}
    assert len(mesh.data.polygons) == after
    # And a preview of the trimmed mesh marks nothing.
    assert bpy.ops.uw.trim_preview() == {"FINISHED"}
    assert not face_attribute(mesh.data, blender_trim.PREVIEW_ATTRIBUTE).any()
    # ed.undo needs a window, which background bpy has not: check the operators
    # declare UNDO (each deletion is one operator call, so one undo step).
    for name in ("preview", "apply", "keep_largest", "long_faces"):
        assert "UNDO" in getattr(bpy.types, f"UW_OT_trim_{name}").bl_options


def test_apply_after_an_edit_does_not_use_the_old_labels(empty_blend, survey):
    # Preview, then the geometry changes (one vertex moved): the labels are stale, so
    # Apply classifies again instead of deleting what the preview marked.
    bpy = empty_blend
    mesh = ts.blender_scene(bpy, survey)
    before = len(mesh.data.polygons)
    assert bpy.ops.uw.trim_preview() == {"FINISHED"}
    assert blender_trim.preview_mask(mesh) is not None
    # A label no classification would give: everything is cocoon.
    mesh.data.attributes[blender_trim.PREVIEW_ATTRIBUTE].data.foreach_set("value", np.ones(before, bool))
    mesh.data.vertices[0].co.z += 1e-3
    assert blender_trim.preview_mask(mesh) is None
    assert bpy.ops.uw.trim_apply() == {"FINISHED"}
    removed = before - len(mesh.data.polygons)
    truth = int(survey.truth_cocoon.sum())
    assert 0.8 * truth < removed < 1.2 * truth  # the cocoon, not the whole mesh


def test_edit_mode_preview_and_apply(empty_blend, survey):
    bpy = empty_blend
    mesh = ts.blender_scene(bpy, survey)
    bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.ops.uw.trim_preview() == {"FINISHED"}
    assert mesh.mode == "EDIT"
    assert blender_trim.preview_mask(mesh) is not None  # Edit mode round trips keep it fresh
    assert mesh.mode == "EDIT"
    import bmesh
    bm = bmesh.from_edit_mesh(mesh.data)
    selected = sum(f.select for f in bm.faces)
    assert bpy.ops.uw.trim_apply() == {"FINISHED"}
    assert mesh.mode == "EDIT"
    bm = bmesh.from_edit_mesh(mesh.data)
    assert len(bm.faces) == len(survey.triangles) - selected
    bpy.ops.object.mode_set(mode="OBJECT")
    assert len(mesh.data.polygons) == len(survey.triangles) - selected


def test_quads_vote_by_area(empty_blend):
    bpy = empty_blend
    from uw_addon.blender.mesh import mesh_from_arrays
    # Two quads: one on the sampled plane, one standing 2 m above it.
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                         [0, 0, 2], [1, 0, 2], [1, 1, 2], [0, 1, 2]], float)
    quads = np.array([[0, 1, 2, 3], [4, 5, 6, 7]])
    obj = bpy.data.objects.new("quads", mesh_from_arrays("quads", vertices, quads))
    bpy.context.scene.collection.objects.link(obj)
    cloud = bpy.data.objects.new("cloud", mesh_from_arrays(
        "cloud", np.c_[np.random.default_rng(0).random((500, 2)), np.zeros(500)]))
    bpy.context.scene.collection.objects.link(cloud)
    data = blender_trim.gather(obj, cloud)
    result = blender_trim.classify(data)
    assert result.cocoon.tolist() == [False, True]


def test_several_meshes_selected_is_refused(empty_blend, survey):
    bpy = empty_blend
    mesh = ts.blender_scene(bpy, survey)
    other = bpy.data.objects.new("other", mesh.data.copy())
    bpy.context.scene.collection.objects.link(other)
    other.select_set(True)
    mesh.select_set(True)
    with pytest.raises(RuntimeError, match="several meshes are selected"):
        bpy.ops.uw.trim_preview()
    assert blender_trim.PREVIEW_ATTRIBUTE not in mesh.data.attributes


def test_selected_cloud_is_the_pick(empty_blend, survey):
    bpy = empty_blend
    mesh = ts.blender_scene(bpy, survey, with_points=False, with_cameras=False)
    from uw_addon.blender.mesh import mesh_from_arrays
    cloud = bpy.data.objects.new("my cloud", mesh_from_arrays("my cloud", survey.points))
    bpy.context.scene.collection.objects.link(cloud)
    cloud.select_set(True)
    obj, picked = blender_trim.check_target(mesh, bpy.context.selected_objects)
    assert obj is mesh and picked is cloud


def test_no_point_cloud_is_said_plainly(empty_blend, survey):
    bpy = empty_blend
    mesh = ts.blender_scene(bpy, survey, with_points=False)
    data = blender_trim.gather(mesh)
    assert data.points is None and data.cameras is None
    summary = blender_trim.classify(data).summary()
    assert summary["mode"] == "geometric"
    assert any("no point cloud found" in w for w in summary["warnings"])


def test_empty_mesh_operator_does_nothing(empty_blend):
    bpy = empty_blend
    obj = bpy.data.objects.new("empty", bpy.data.meshes.new("empty"))
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.uw.trim_preview() == {"CANCELLED"}
    assert blender_trim.trim_object(obj)["faces_removed"] == 0


def test_keep_largest_piece_and_remove_long_faces(empty_blend, survey):
    bpy = empty_blend
    mesh = ts.blender_scene(bpy, survey)
    from uw_addon.blender.mesh import mesh_from_arrays
    # Add a loose triangle far away: Keep Largest Piece removes exactly it.
    before = len(mesh.data.polygons)
    island = bpy.data.objects.new("island", mesh_from_arrays(
        "island", np.array([[50, 50, 0], [51, 50, 0], [50, 51, 0]], float), np.array([[0, 1, 2]])))
    bpy.context.scene.collection.objects.link(island)
    with bpy.context.temp_override(active_object=mesh, selected_editable_objects=[mesh, island]):
        bpy.ops.object.join()
    assert len(mesh.data.polygons) == before + 1
    assert bpy.ops.uw.trim_keep_largest() == {"FINISHED"}
    assert len(mesh.data.polygons) == before
    # Long faces: every face with an edge longer than 1 m, checked by direct measurement.
    bpy.context.scene.uw.trim.max_edge_length = 1.0
    longest = face_geometry(survey.vertices, survey.triangles).longest_edges
    assert bpy.ops.uw.trim_long_faces() == {"FINISHED"}
    assert len(mesh.data.polygons) == before - (longest > 1.0).sum()


def textured_object(bpy, vertices, triangles, name="textured"):
    """A mesh object with a UV map from arrays, active and alone selected."""
    from uw_addon.blender.mesh import mesh_from_arrays
    mesh = mesh_from_arrays(name, vertices, triangles)
    mesh.uv_layers.new(name="UVMap").data.foreach_set(
        "uv", np.ascontiguousarray(vertices[triangles.ravel(), :2], np.float32).ravel())
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    for other in bpy.context.view_layer.objects:
        other.select_set(other is obj)
    return obj


def test_keep_largest_piece_keeps_a_textured_mesh_split_at_its_uv_seams(empty_blend):
    # The pipeline's textured mesh has one vertex copy per UV chart: by vertex index its
    # largest "piece" is one chart (a quarter here), by position it is the whole square.
    bpy = empty_blend
    vertices, triangles, square = ts.seam_split_model()
    obj = textured_object(bpy, vertices, triangles)
    assert len(obj.data.vertices) == len(vertices)  # no merging on the way in
    assert bpy.ops.uw.trim_keep_largest() == {"FINISHED"}
    assert len(obj.data.polygons) == square  # the two islands went, every chart stayed
    assert len(obj.data.vertices) == len(vertices) - 2 * 9 and "UVMap" in obj.data.uv_layers


def test_a_deletion_of_more_than_half_of_the_mesh_needs_a_confirmation(empty_blend, capfd):
    # Five equal squares apart: the largest piece is a fifth of the mesh. From a script
    # (no confirmation dialog) the operator refuses, names the figures and deletes nothing.
    bpy = empty_blend
    parts = [ts.grid(3, size=0.2, z=2.0 * k) for k in range(5)]
    vertices = np.vstack([v for v, _ in parts])
    triangles = np.vstack([t + 9 * k for k, (_, t) in enumerate(parts)])
    obj = textured_object(bpy, vertices, triangles)
    with pytest.raises(RuntimeError, match="would delete 32 of 40 faces .80% of the area. of 'textured'"
                                           ".*more than half"):
        bpy.ops.uw.trim_keep_largest()
    assert len(obj.data.polygons) == 40
    bpy.context.scene.uw.trim.max_edge_length = 0.01  # every face: Remove Long Faces asks too
    with pytest.raises(RuntimeError, match="would delete 40 of 40 faces"):
        bpy.ops.uw.trim_long_faces()
    assert len(obj.data.polygons) == 40
    assert bpy.ops.uw.trim_keep_largest(allow_large_removal=True) == {"FINISHED"}
    assert len(obj.data.polygons) == 8
    # (The panel's path, invoke and its confirmation, needs a window: background bpy calls
    # execute even for INVOKE_DEFAULT, so it refuses there as above.)


def test_cli_trims_a_saved_scene_and_a_second_run_removes_nothing(empty_blend, survey, tmp_path):
    bpy = empty_blend
    ts.blender_scene(bpy, survey)
    from uw_addon.blender.session import save_blend
    source = save_blend(tmp_path / "in.blend")
    stamp = source.stat().st_mtime_ns
    out = tmp_path / "out.blend"
    first = run_cli("trim", "--blend", source, "--object", "survey_mesh", "--out", out, "--json")
    assert first.returncode == 0, first.stderr
    figures = last_json(first.stdout)
    assert figures["faces_before"] == len(survey.triangles)
    assert 0 < figures["faces_removed"] < figures["faces_before"]
    areas = face_geometry(survey.vertices, survey.triangles).areas
    truth_fraction = areas[survey.truth_cocoon].sum() / areas.sum()
    assert figures["area_removed_fraction"] == pytest.approx(truth_fraction, abs=0.03)
    assert source.stat().st_mtime_ns == stamp  # the input is never modified
    second = run_cli("trim", "--blend", out, "--object", "survey_mesh", "--json")
    assert second.returncode == 0, second.stderr
    assert last_json(second.stdout)["faces_removed"] == 0


def test_cli_wrong_pairing_warns_and_keeps_everything(empty_blend, survey, tmp_path):
    bpy = empty_blend
    ts.blender_scene(bpy, survey)
    bpy.data.objects["survey_points"].location = (500.0, 0.0, 0.0)
    from uw_addon.blender.session import save_blend
    source = save_blend(tmp_path / "in.blend")
    result = run_cli("trim", "--blend", source, "--object", "survey_mesh", "--json")
    assert result.returncode == 0, result.stderr
    assert last_json(result.stdout)["faces_removed"] == 0
    assert "do not belong together" in result.stderr


def test_cli_unknown_object_is_a_plain_error(tmp_path, empty_blend):
    from uw_addon.blender.session import save_blend
    source = save_blend(tmp_path / "in.blend")
    result = run_cli("trim", "--blend", source, "--object", "nope", "--json")
    assert result.returncode == 1
    assert "no object named 'nope'" in last_json(result.stdout)["error"]


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
def test_delete_faces_removes_exactly_the_mask(empty_blend, mode):
    # A grid whose faces carry their own index: what is left must be the unmasked faces,
    # in order, with their attributes and UVs, hidden faces included, and no loose vertices.
    bpy = empty_blend
    from uw_addon.blender.mesh import mesh_from_arrays
    n = 30
    grid = np.stack(np.meshgrid(np.arange(n), np.arange(n)), -1).reshape(-1, 2)
    vertices = np.c_[grid, np.zeros(len(grid))].astype(float)
    index = np.arange(n * n).reshape(n, n)
    quads = np.stack([index[:-1, :-1], index[:-1, 1:], index[1:, 1:], index[1:, :-1]], -1).reshape(-1, 4)
    mesh = mesh_from_arrays("grid", vertices, quads)
    mesh.attributes.new("face_id", "INT", "FACE").data.foreach_set("value", np.arange(len(quads)))
    uv = mesh.uv_layers.new(name="UVMap")
    corner_uv = vertices[quads.ravel(), :2] / n
    uv.data.foreach_set("uv", corner_uv.astype(np.float32).ravel())
    hidden = np.zeros(len(quads), bool)
    hidden[::7] = True
    mesh.polygons.foreach_set("hide", hidden)
    obj = bpy.data.objects.new("grid", mesh)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    mask = np.random.default_rng(2).random(len(quads)) < 0.4
    assert (mask & hidden).any()
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
    assert blender_trim.delete_faces(obj, mask) == mask.sum()
    assert obj.mode == mode
    bpy.ops.object.mode_set(mode="OBJECT")
    kept = quads[~mask]
    assert len(mesh.polygons) == len(kept)
    assert face_attribute(mesh, "face_id", np.int32).tolist() == np.flatnonzero(~mask).tolist()
    assert len(mesh.vertices) == len(np.unique(kept))
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    corners = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", corners)
    np.testing.assert_array_equal(co.reshape(-1, 3)[corners], vertices[kept.ravel()])
    got_uv = np.empty(len(mesh.loops) * 2, np.float32)
    mesh.uv_layers["UVMap"].data.foreach_get("uv", got_uv)
    np.testing.assert_allclose(got_uv.reshape(-1, 2), vertices[kept.ravel(), :2] / n, atol=1e-6)


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
def test_geometric_mode_twice_removes_nothing_the_second_time(empty_blend, survey, mode):
    """No point cloud: the operators keep the first trim's scale on the mesh it left, so
    Preview + Apply a second time marks nothing; after a remesh-like edit it measures afresh."""
    bpy = empty_blend
    mesh = ts.blender_scene(bpy, survey, with_points=False)
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.ops.uw.trim_preview() == {"FINISHED"}
    assert bpy.ops.uw.trim_apply() == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    after_first = len(mesh.data.polygons)
    assert after_first < len(survey.triangles)
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.ops.uw.trim_preview() == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    assert not blender_trim.preview_mask(mesh).any()
    assert blender_trim.trim_object(mesh)["faces_removed"] == 0
    assert len(mesh.data.polygons) == after_first
    data = blender_trim.gather(mesh)
    assert data.reference  # still exactly the trimmed mesh, where it was
    data.reference = {}
    measured_afresh = int(blender_trim.classify(data).cocoon.sum())
    # Scaled up ten times, the old scale would mark every face: it must be measured afresh
    # (and a fresh measurement does not depend on the scale).
    mesh.scale = (10.0, 10.0, 10.0)
    bpy.context.view_layer.update()
    assert blender_trim.gather(mesh).reference == {}
    assert blender_trim.trim_object(mesh)["faces_removed"] == measured_afresh < 0.1 * after_first
    # Any other edit of the geometry (a vertex moved) measures afresh too.
    assert blender_trim.gather(mesh).reference  # that trim kept its own scale
    mesh.data.vertices[0].co.x += 0.01
    assert blender_trim.gather(mesh).reference == {}


def test_picked_cameras_are_used_and_take_the_render_size(empty_blend, survey, tmp_path, capfd):
    """Cameras kept elsewhere (another tool's scene): picked as a collection in the panel or
    with --cameras; without the importer's size they take the scene's render size."""
    bpy = empty_blend
    mesh = ts.blender_scene(bpy, survey, with_cameras=False)
    assert blender_trim.gather(mesh).cameras is None  # nothing found on its own
    rig = bpy.data.collections.new("dive cameras")
    bpy.context.scene.collection.children.link(rig)
    c = survey.cameras
    for j, camera in enumerate(c):
        cam = ts.blender_camera(bpy, f"diver{j:03d}", camera.R, camera.t, camera.fx, camera.width, camera.height)
        del cam["colmap_width"], cam["colmap_height"]  # as another tool leaves them
        rig.objects.link(cam)
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = c[0].width, c[0].height
    scene.render.resolution_percentage = 100
    bpy.context.view_layer.update()
    picked = blender_trim.gather(mesh, camera_objects=list(rig.all_objects)).cameras
    assert len(picked) == len(c)
    np.testing.assert_allclose([p.K for p in picked], [camera.K for camera in c], rtol=1e-5)
    np.testing.assert_allclose([p.t for p in picked], [camera.t for camera in c], atol=1e-5)
    np.testing.assert_allclose([p.R for p in picked], [camera.R for camera in c], atol=1e-6)
    capfd.readouterr()
    assert bpy.ops.uw.trim_preview() == {"FINISHED"}  # not picked: points only
    bpy.context.scene.uw.trim.cameras = rig
    assert bpy.ops.uw.trim_preview() == {"FINISHED"}  # picked in the panel
    reports = [line for line in capfd.readouterr().out.splitlines() if "Marked" in line]
    assert len(reports) == 2
    assert "criteria: points)" in reports[0] and "criteria: points+cameras)" in reports[1], reports
    from uw_addon.blender.session import save_blend
    source = save_blend(tmp_path / "picked.blend")
    done = run_cli("trim", "--blend", source, "--object", mesh.name, "--cameras", "dive cameras", "--json")
    assert done.returncode == 0, done.stderr
    assert last_json(done.stdout)["mode"] == "points+cameras"
    missing = run_cli("trim", "--blend", source, "--object", mesh.name, "--cameras", "nope", "--json")
    assert missing.returncode != 0 and "no collection named 'nope'" in last_json(missing.stdout)["error"]


def test_a_pending_preview_does_not_lend_its_scale_to_other_deletions(empty_blend, survey):
    """Only the trim that measured the scale keeps it: Keep Largest Piece after a geometric
    preview is another deletion, and the next trim measures afresh."""
    bpy = empty_blend
    mesh = ts.blender_scene(bpy, survey, with_points=False)
    assert bpy.ops.uw.trim_preview() == {"FINISHED"}
    assert blender_trim.preview_reference(mesh)  # the preview measured one
    blender_trim.keep_largest_piece(mesh)
    assert blender_trim.TRIM_REFERENCE not in mesh
    assert blender_trim.gather(mesh).reference == {}
