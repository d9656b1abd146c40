"""Issue 15: every stage operator runs with arguments only (``bpy.ops.uw.x(option=...)``),
the scene's settings untouched, and does what the CLI does with the same options."""

import cv2
import numpy as np
import pytest

from conftest import run_cli
from trim_synthetic import survey  # noqa: F401 (fixture)


def settings_snapshot(group):
    return {p.identifier: getattr(group, p.identifier) for p in group.bl_rna.properties
            if p.identifier not in ("rna_type", "name") and p.type != "POINTER"}


@pytest.fixture
def untouched(empty_blend):
    """Asserts after the test that no scene setting was changed by the calls."""
    uw = empty_blend.context.scene.uw
    groups = ("enhance", "reconstruct", "import_model", "trim", "recolour")
    before = {name: settings_snapshot(getattr(uw, name)) for name in groups}
    yield empty_blend
    after = {name: settings_snapshot(getattr(uw, name)) for name in groups}
    for name in groups:  # what a finished run records for the panel may change, nothing else
        for key in ("last_summary", "fpn_file", "directory"):
            before[name].pop(key, None), after[name].pop(key, None)
    assert after == before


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
    from test_enhance_operator import flat_field_stops
    bpy = untouched
    flat_field_stops(tmp_path / "stops", np.random.default_rng(7))
    npz = tmp_path / "cal" / "fpn.npz"
    assert bpy.ops.uw.enhance_calibrate_fpn(fpn_stops_dir=str(tmp_path / "stops"), fpn_output=str(npz)) == {"FINISHED"}
    assert npz.is_file()


def test_trim_with_arguments(untouched, survey):
    import trim_synthetic as ts
    from uw_addon.blender import trim as blender_trim
    from uw_addon.geometry.mesh import face_geometry
    bpy = untouched
    mesh = ts.blender_scene(bpy, survey)
    points = bpy.data.objects["survey_points"]
    points["uw_role"] = "other"  # only the argument can name it now
    assert bpy.ops.uw.trim_preview(points_name=points.name, far_spacing=3.0, use_cameras=False) == {"FINISHED"}
    marked = np.zeros(len(mesh.data.polygons), bool)
    mesh.data.attributes[blender_trim.PREVIEW_ATTRIBUTE].data.foreach_get("value", marked)
    assert marked.any()
    with pytest.raises(RuntimeError, match="no object named 'nothing'"):
        bpy.ops.uw.trim_preview(points_name="nothing")
    before = len(mesh.data.polygons)
    longest = face_geometry(survey.vertices, survey.triangles).longest_edges
    assert bpy.ops.uw.trim_long_faces(max_edge_length=1.0) == {"FINISHED"}
    assert len(mesh.data.polygons) == before - (longest > 1.0).sum()


def test_recolour_with_arguments(untouched, tmp_path):
    from recolour_scene import cast_pages, textured_object
    bpy = untouched
    pages, _ = cast_pages(128)
    paths = []
    for k, page in enumerate(pages):
        paths.append(tmp_path / f"wreck_{k}.png")
        cv2.imwrite(str(paths[-1]), page)
    obj = textured_object(bpy, "Wreck", [bpy.data.images.load(str(p)) for p in paths])
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    picture = tmp_path / "swatches.png"
    assert bpy.ops.uw.recolour_textures(strength=0.5, erode_px=2, picture=str(picture)) == {"FINISHED"}
    assert picture.is_file()  # the scene's Picture is empty: only the argument asks for it


def test_reconstruct_with_arguments_imports_the_model(untouched, pool_small, tmp_path):
    bpy = untouched
    workspace = tmp_path / "ws"
    assert bpy.ops.uw.reconstruct(images_dir=str(pool_small), workspace_dir=str(workspace), undistort=False,
                                  dense=False, max_image_size=400, import_after=True) == {"FINISHED"}
    assert (workspace / "sparse" / "0").is_dir()
    (collection,) = [c for c in bpy.data.collections if "uw_source" in c]
    cameras = [o for o in collection.all_objects if o.get("uw_role") == "camera"]
    assert len(cameras) >= 3
    assert bpy.context.scene.uw.reconstruct.last_summary.startswith(f"{len(cameras)}/10 photos registered")
