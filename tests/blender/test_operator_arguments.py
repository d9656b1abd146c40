"""Issue 15: every stage operator runs with arguments only (``bpy.ops.uw.x(option=...)``),
the scene's settings untouched, and does what the CLI does with the same options."""

import cv2
import numpy as np
import pytest

from tests.helpers import last_json, run_cli


RECORDED = ("last_summary", "fpn_file", "directory")  # what a finished run records for the panel


def settings_off_default(bpy):
    """The scene's uw settings (every group of them) that differ from their defaults, as
    (group, name, value)."""
    changed = []
    groups = [prop.identifier for prop in bpy.context.scene.uw.bl_rna.properties
              if prop.type == "POINTER" and prop.identifier != "rna_type"]
    assert groups
    for group_name in groups:
        group = getattr(bpy.context.scene.uw, group_name)
        for prop in group.bl_rna.properties:
            name = prop.identifier
            if name in ("rna_type", "name") + RECORDED:
                continue
            value = getattr(group, name)
            if prop.type == "POINTER":
                default = None
            elif getattr(prop, "is_array", False):
                value, default = tuple(value), tuple(prop.default_array)
            else:
                default = prop.default
            if value != (pytest.approx(default) if prop.type == "FLOAT" else default):
                changed.append((group_name, name, value))
    return changed


@pytest.fixture
def untouched(empty_blend):
    """Asserts after the test that the scene's settings are still their defaults: the calls
    gave every option as an argument (tests that open another file check it themselves)."""
    assert settings_off_default(empty_blend) == []
    yield empty_blend
    assert settings_off_default(empty_blend) == []


def test_every_stage_operator_declares_its_options(extension):
    import bpy
    expected = {"enhance_images": {"input_dir", "output_dir", "method", "tile", "clip_limit", "jobs", "window"},
                "enhance_preview": {"preview_photo", "method", "strength"},
                "enhance_calibrate_fpn": {"fpn_stops_dir", "fpn_output"},
                "reconstruct": {"images_dir", "workspace_dir", "matcher", "dense", "import_after"},
                "import_colmap": {"directory", "import_points", "point_size", "image_planes"},
                "trim_preview": {"far_spacing", "use_cameras", "points_name", "cameras_name"},
                "trim_apply": {"far_spacing", "use_cameras", "points_name", "cameras_name"},
                "trim_long_faces": {"max_edge_length"},
                "recolour_textures": {"strength", "use_otsu", "erode_px", "picture"},
                "run_pipeline": {"images_dir", "out_dir", "enhance", "dense", "dense_quality", "trim", "recolour",
                                 "mesh_depth", "page_size"}}
    for name, options in expected.items():
        declared = {p.identifier for p in getattr(bpy.ops.uw, name).get_rna_type().properties}
        assert options <= declared, (name, options - declared)
    for name in ("reconstruct", "import_colmap", "trim_preview", "recolour_textures"):  # they change the scene
        assert {"REGISTER", "UNDO"} <= getattr(bpy.types, f"UW_OT_{name}").bl_options, name


def photo(seed):
    rng = np.random.default_rng(seed)
    grey = cv2.GaussianBlur(rng.random((90, 120)).astype(np.float32), (0, 0), 2) * 255
    return np.dstack([grey * 0.9, grey * 0.8, grey * 0.3]).astype(np.uint8)


def test_enhance_with_arguments_writes_what_the_cli_writes(untouched, tmp_path):
    bpy = untouched
    photos = tmp_path / "in"
    photos.mkdir()
    for i in range(2):
        cv2.imwrite(str(photos / f"p{i}.jpg"), photo(i))
    assert bpy.ops.uw.enhance_images(input_dir=str(photos), output_dir=str(tmp_path / "op"), tile=4,
                                     clip_limit=3.0, strength=0.5, jobs=1) == {"FINISHED"}
    result = run_cli("enhance", photos, "--out", tmp_path / "cli", "--tile", 4, "--clip-limit", 3.0,
                     "--strength", 0.5, "--jobs", 1)
    assert result.returncode == 0, result.stderr
    for name in ("p0.jpg", "p1.jpg"):
        assert (tmp_path / "op" / name).read_bytes() == (tmp_path / "cli" / name).read_bytes()
    # The scene's default (tile 16) would give another picture: the argument was used.
    default = run_cli("enhance", photos, "--out", tmp_path / "default", "--jobs", 1)
    assert default.returncode == 0
    assert (tmp_path / "default" / "p0.jpg").read_bytes() != (tmp_path / "op" / "p0.jpg").read_bytes()

    assert bpy.ops.uw.enhance_preview(preview_photo=str(photos / "p0.jpg"),
                                      output_dir=str(tmp_path / "op")) == {"FINISHED"}
    assert (tmp_path / "op_previews" / "p0.png").is_file()


def test_calibrate_fpn_with_arguments(untouched, tmp_path):
    from tests.synthetic.photo_files import flat_field_stops
    bpy = untouched
    flat_field_stops(tmp_path / "stops", np.random.default_rng(7))
    npz = tmp_path / "cal" / "fpn.npz"
    assert bpy.ops.uw.enhance_calibrate_fpn(fpn_stops_dir=str(tmp_path / "stops"), fpn_output=str(npz)) == {"FINISHED"}
    assert npz.is_file()


def cli_json(*args):
    result = run_cli(*args, "--json")
    assert result.returncode == 0, result.stderr[-3000:]
    return last_json(result.stdout)


def test_trim_preview_and_apply_with_arguments_do_what_the_cli_does(untouched, survey, tmp_path):
    from tests.synthetic import trim_scene as ts
    from uw_addon.blender import trim as blender_trim
    from uw_addon.geometry.mesh import face_geometry
    bpy = untouched

    def fresh_scene():
        bpy.ops.wm.read_homefile(use_empty=True)
        mesh = ts.blender_scene(bpy, survey)
        bpy.data.objects["survey_points"]["uw_role"] = "other"  # only the argument can name it now
        return mesh

    mesh = fresh_scene()
    blend = tmp_path / "survey.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    cli = cli_json("trim", "--blend", blend, "--object", mesh.name, "--points", "survey_points",
                   "--far-spacing", 3.0, "--no-cameras")
    # The scene's defaults (4.5 spacings, with the cameras) take other faces: the arguments count.
    default = cli_json("trim", "--blend", blend, "--object", mesh.name, "--points", "survey_points")
    assert cli["faces_removed"] > 0 and default["faces_removed"] != cli["faces_removed"]

    mesh = fresh_scene()
    assert bpy.ops.uw.trim_preview(points_name="survey_points", far_spacing=3.0, use_cameras=False) == {"FINISHED"}
    marked = np.zeros(len(mesh.data.polygons), bool)
    mesh.data.attributes[blender_trim.PREVIEW_ATTRIBUTE].data.foreach_get("value", marked)
    assert marked.sum() == cli["faces_removed"]
    with pytest.raises(RuntimeError, match="no object named 'nothing'"):
        bpy.ops.uw.trim_preview(points_name="nothing")

    mesh = fresh_scene()  # no preview to reuse: Apply classifies with its own arguments
    before = len(mesh.data.polygons)
    assert bpy.ops.uw.trim_apply(points_name="survey_points", far_spacing=3.0, use_cameras=False) == {"FINISHED"}
    assert before - len(mesh.data.polygons) == cli["faces_removed"]

    mesh = fresh_scene()
    longest = face_geometry(survey.vertices, survey.triangles).longest_edges
    assert bpy.ops.uw.trim_long_faces(max_edge_length=1.0) == {"FINISHED"}
    assert len(mesh.data.polygons) == before - (longest > 1.0).sum()


def test_recolour_with_arguments_writes_what_the_cli_writes(untouched, tmp_path):
    from tests.synthetic.recolour_scene import cast_pages, textured_object
    bpy = untouched
    pages, _ = cast_pages(128)

    def scene_on(folder):
        folder.mkdir()
        paths = [folder / f"wreck_{k}.png" for k in range(len(pages))]
        for path, page in zip(paths, pages):
            assert cv2.imwrite(str(path), page)
        obj = textured_object(bpy, "Wreck", [bpy.data.images.load(str(p)) for p in paths])
        bpy.context.view_layer.objects.active = obj
        obj.select_set(True)
        return paths

    cli_paths = scene_on(tmp_path / "cli")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "cli" / "scene.blend"))
    cli = cli_json("recolour", "--blend", tmp_path / "cli" / "scene.blend", "--object", "Wreck",
                   "--strength", 0.5, "--erode", 2, "--otsu")
    # Strength 0.5: half the cast removed (the scene's default, 1, would remove all of it).
    assert np.allclose(cli["shift"], -0.5 * np.array(cli["cast_before"]), atol=0.5), cli  # clipping: not exact

    bpy.ops.wm.read_homefile(use_empty=True)
    op_paths = scene_on(tmp_path / "op")
    picture = tmp_path / "swatches.png"
    assert bpy.ops.uw.recolour_textures(strength=0.5, erode_px=2, use_otsu=True, picture=str(picture)) == {"FINISHED"}
    assert picture.is_file()  # the scene's Picture is empty: only the argument asks for it
    for op_path, cli_path in zip(op_paths, cli_paths):
        assert op_path.read_bytes() == cli_path.read_bytes(), op_path.name


@pytest.fixture
def small_model(tmp_path):
    """A synthetic COLMAP model (pycolmap): 4 cameras, 300 points."""
    from uw_addon import deps
    pycolmap = deps.pycolmap()
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_frames_per_rig, options.num_points3D = 1, 4, 300
    folder = tmp_path / "model"
    folder.mkdir()
    pycolmap.synthesize_dataset(options).write_binary(str(folder))
    return folder


def imported_figures(bpy):
    """What an import made, by role: counts, each camera's pose and lens, the cloud's points and
    display radius."""
    from collections import Counter
    objects = [o for o in bpy.data.objects if "uw_role" in o]
    figures = {"roles": Counter(o["uw_role"] for o in objects), "cameras": {}, "points": {}}
    for obj in objects:
        if obj["uw_role"] == "camera":
            camera = obj.data
            figures["cameras"][obj.name] = (np.array(obj.matrix_world), camera.lens, camera.sensor_width,
                                            camera.shift_x, camera.shift_y, obj.get("colmap_width"))
        elif obj["uw_role"] == "points":
            modifier = obj.modifiers["Point Display"]
            radius = modifier[modifier.node_group.interface.items_tree["Radius"].identifier]
            figures["points"][obj.name] = (len(obj.data.vertices), round(radius, 6))
    return figures


def assert_same_import(ours, theirs):
    assert ours["roles"] == theirs["roles"]
    assert ours["points"] == theirs["points"]
    assert ours["cameras"].keys() == theirs["cameras"].keys()
    for name, (matrix, *lens) in ours["cameras"].items():
        their_matrix, *their_lens = theirs["cameras"][name]
        assert np.allclose(matrix, their_matrix, atol=1e-6), name
        assert lens == pytest.approx(their_lens), name


def test_import_with_arguments_builds_what_the_cli_builds(untouched, small_model, tmp_path):
    bpy = untouched
    blend = tmp_path / "cli.blend"
    cli_json("import", small_model, "--blend", blend, "--point-radius", 0.05, "--animate", "--no-photos")
    assert bpy.ops.uw.import_colmap(directory=str(small_model), point_size=0.05, animate=True,
                                    import_photos=False) == {"FINISHED"}
    assert settings_off_default(bpy) == []
    ours = imported_figures(bpy)
    # The arguments were used: a camera path, the radius asked (the default is from the model's size).
    assert ours["roles"] == {"camera": 4, "points": 1, "camera_path": 1}, ours["roles"]
    assert [radius for _, radius in ours["points"].values()] == [0.05]
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    assert_same_import(ours, imported_figures(bpy))


def sparse_figures(workspace):
    """A workspace's figures: keypoints per photo and the matched pairs (deterministic: SIFT on the
    CPU, the matcher's choice of pairs), the camera model, the registered photos and the points."""
    import sqlite3

    import pycolmap
    with sqlite3.connect(workspace / "database.db") as db:
        keypoints = dict(db.execute("select name, rows from images join keypoints using (image_id)"))
        pairs = db.execute("select count(*) from matches").fetchone()[0]
    model = pycolmap.Reconstruction(str(workspace / "sparse" / "0"))
    figures = {"keypoints": keypoints, "pairs": pairs,
               "models": {camera.model.name for camera in model.cameras.values()},
               "registered": model.num_reg_images(), "points": model.num_points3D()}
    depth_maps = sorted((workspace / "dense" / "stereo" / "depth_maps").glob("*.geometric.bin"))
    if depth_maps:  # COLMAP's header, "width&height&channels&": the dense quality's image scale
        figures["depth_map_sizes"] = {tuple(int(v) for v in path.read_bytes()[:20].split(b"&")[:2])
                                      for path in depth_maps}
        figures["depth_maps"] = len(depth_maps)
        figures["meshed"] = (workspace / "meshed-poisson.ply").is_file()
    return figures


# Options that differ from the defaults (exhaustive matching, SIMPLE_RADIAL, native size, medium
# dense quality), each with a deterministic trace in the workspace: the matched pairs, the camera
# model, the keypoints, the depth maps' size.
RECONSTRUCT_ARGUMENTS = dict(matcher="sequential", sequential_overlap=3, camera_model="PINHOLE", max_image_size=300)
DENSE_ARGUMENTS = dict(undistort=True, dense=True, dense_quality="low")


@pytest.fixture(scope="module")
def cli_workspace(pool_small, tmp_path_factory):
    """The CLI's reconstruction with the dense stage (about 40 s here, 20 of them dense)."""
    workspace = tmp_path_factory.mktemp("cli_reconstruct") / "ws"
    cli_json("reconstruct", pool_small, "--workspace", workspace, "--matcher", "sequential", "--sequential-overlap", 3,
             "--camera-model", "PINHOLE", "--max-image-size", 300, "--dense", "--dense-quality", "low")
    return sparse_figures(workspace)


def assert_same_reconstruction(ours, cli):
    """COLMAP's matching and mapping are multi-threaded, not repeatable: two CLI runs with these
    options registered 7 and 8 of the 10 photos with 1204 and 1319 points. Keypoints and the
    matched pairs are exact; the model within those bounds."""
    assert ours["keypoints"] == cli["keypoints"] and len(ours["keypoints"]) == 10
    assert ours["pairs"] == cli["pairs"] < 45  # exhaustive matching would match all 45 pairs
    assert ours["models"] == cli["models"] == {"PINHOLE"}
    assert min(ours["registered"], cli["registered"]) >= 5 and abs(ours["registered"] - cli["registered"]) <= 2
    assert abs(ours["points"] - cli["points"]) <= 0.3 * cli["points"]


def test_reconstruct_and_dense_without_import_write_what_the_cli_writes(untouched, pool_small, cli_workspace,
                                                                         tmp_path):
    """The dense stage has no operator of its own: it is Reconstruct's Dense Surface."""
    bpy = untouched
    workspace = tmp_path / "ws"
    assert bpy.ops.uw.reconstruct(images_dir=str(pool_small), workspace_dir=str(workspace), import_after=False,
                                  **RECONSTRUCT_ARGUMENTS, **DENSE_ARGUMENTS) == {"FINISHED"}
    ours = sparse_figures(workspace)
    assert_same_reconstruction(ours, cli_workspace)
    # Low quality: quarter-side depth maps of the 400 x 225 photos (medium, the default, is half).
    assert ours["depth_map_sizes"] == cli_workspace["depth_map_sizes"] == {(100, 56)}
    assert ours["depth_maps"] == ours["registered"] and ours["meshed"] and cli_workspace["meshed"]
    assert not [o for o in bpy.data.objects if "uw_role" in o]  # Import When Done is on by default


def test_reconstruct_with_import_builds_what_the_cli_builds(untouched, pool_small, cli_workspace, tmp_path):
    bpy = untouched
    workspace = tmp_path / "ws"
    assert bpy.ops.uw.reconstruct(images_dir=str(pool_small), workspace_dir=str(workspace), import_after=True,
                                  undistort=False, dense=False, **RECONSTRUCT_ARGUMENTS) == {"FINISHED"}
    ours = sparse_figures(workspace)
    assert_same_reconstruction(ours, cli_workspace)
    assert bpy.context.scene.uw.reconstruct.last_summary.startswith(f"{ours['registered']}/10 photos registered")
    assert settings_off_default(bpy) == []
    imported = imported_figures(bpy)
    assert imported["roles"]["camera"] == ours["registered"]
    # The same workspace imported by the CLI (the photos beside it: the originals, no undistortion).
    blend = tmp_path / "cli.blend"
    cli_json("import", workspace, "--blend", blend, "--images", pool_small)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    assert_same_import(imported, imported_figures(bpy))


@pytest.mark.slow
def test_pipeline_with_arguments_runs_what_the_cli_runs(untouched, pool_small, tmp_path):
    """The CLI, run after the operator on its output folder with the same options, finds every
    stage's record up to date (a record holds the stage's options: one the operator ignored
    would differ, and the stage would run again), and builds the same scene from it."""
    import json
    bpy = untouched
    out = tmp_path / "out"
    assert bpy.ops.uw.run_pipeline(images_dir=str(pool_small), out_dir=str(out), enhance=False, dense=False,
                                   trim=False, recolour=False, mesh_depth=6, page_size="2048") == {"FINISHED"}
    ours = json.loads((out / "summary.json").read_text())["steps"]
    assert "enhance" not in ours and "recolour" not in ours["blender"]
    assert ours["surface"]["mesh_source"] == "sparse" and "faces_removed" not in ours["surface"]  # no trim
    cli = cli_json("pipeline", pool_small, "--out", out, "--no-enhance", "--no-dense", "--no-trim", "--no-recolour",
                   "--mesh-depth", 6, "--page-size", 2048)
    assert {"reconstruct", "surface"} <= set(cli["skipped"]), cli["skipped"]
    for key in ("cameras", "points", "mesh_faces"):
        assert ours["blender"][key] == cli["steps"]["blender"][key], key


# Adjust Last Operation (F9) is Undo, then the operator again with the changed arguments.
REDO_RERUNS = ("import_colmap", "import_colmap_file", "use_colmap_camera", "trim_preview", "trim_apply",
               "trim_keep_largest", "trim_long_faces")
REDO_REFUSES = ("reconstruct", "recolour_textures", "run_pipeline")  # files Undo cannot bring back, minutes


def test_redo_panel_shows_the_arguments_of_the_operators_it_can_re_run(extension):
    """Background Blender has no undo stack (``bpy.ops.ed.undo.poll()`` is false, windows or not),
    so the redo itself cannot run here: what can be read off the operators is checked."""
    import bpy

    from tests.blender.recording_layout import RecordingLayout
    from uw_photogrammetry import operators
    from uw_photogrammetry.operators.jobs import JobOperator
    undoable = {cls.bl_idname.split(".")[1] for module in operators.SHARED_MODULES + operators.STAGE_MODULES
                for cls in module.classes if issubclass(cls, bpy.types.Operator)
                and {"REGISTER", "UNDO"} <= set(getattr(getattr(bpy.types, cls.__name__), "bl_options", ()))}
    assert undoable == set(REDO_RERUNS + REDO_REFUSES)  # each scene-changing operator says which it is
    for name in REDO_REFUSES:
        cls = getattr(bpy.types, f"UW_OT_{name}")
        assert issubclass(cls, JobOperator) and cls.no_redo_reason, name
    for name in REDO_RERUNS:
        cls = getattr(bpy.types, f"UW_OT_{name}")
        assert not issubclass(cls, JobOperator) or cls.no_redo_reason is None, name
        rna = getattr(bpy.ops.uw, name).get_rna_type()
        shown = {p.identifier for p in rna.properties if p.identifier != "rna_type" and not p.is_hidden}
        assert set(getattr(cls, "argument_names", ())) <= shown, name
        if "draw" in dir(cls) and callable(cls.draw):  # its own redo panel: every import option in it
            rows = []
            defaults = {p.identifier: getattr(p, "default", "") for p in rna.properties}
            cls.draw(type("Operator", (), dict(defaults, layout=RecordingLayout(rows), bl_rna=rna))(), bpy.context)
            drawn = {row["identifier"] for row in rows if row["kind"] == "prop"}
            assert shown - {"directory", "filepath", "filter_folder"} <= drawn, (name, shown - drawn)
