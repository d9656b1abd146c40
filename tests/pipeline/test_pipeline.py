"""The whole chain on a small cut of the shipped sample: photos in, .blend and .glb out."""

import json
import re
from pathlib import Path
import struct

import pytest

from tests.helpers import ROOT, last_json, run_cli
from uw_addon.pipeline.stages import STAGE_NAMES

pytestmark = pytest.mark.slow  # the whole chain runs, about 30 s


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory):
    import cv2
    folder = tmp_path_factory.mktemp("pipeline")
    images = folder / "images"
    images.mkdir()
    for path in sorted((ROOT / "samples" / "pool" / "images").glob("*.jpg"))[:6]:
        photo = cv2.imread(str(path))
        cv2.imwrite(str(images / path.name), cv2.resize(photo, (480, 270), interpolation=cv2.INTER_AREA))
    out = folder / "out"
    result = run_cli("pipeline", images, "--out", out, "--page-size", "1024", "--pages", "1",
                     "--mesh-depth", "7", "--json", timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    # The report's headless renders print EGL errors from Blender's C code and render all the
    # same: the user sees none of it (it goes to the debug log).
    assert "EGL" not in result.stderr, result.stderr[-3000:]
    return out, last_json(result.stdout)


def read_glb(path):
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2 and length == len(data)
    chunk_length, chunk_type = struct.unpack_from("<I4s", data, 12)
    assert chunk_type == b"JSON"
    return json.loads(data[20:20 + chunk_length])


def test_every_stage_ran_and_reported(pipeline_run):
    out, summary = pipeline_run
    steps = summary["steps"]
    assert steps["enhance"]["processed"] == 6 and not steps["enhance"]["failed"]
    assert steps["reconstruct"]["registered"] == 6
    assert steps["reconstruct"]["rms_after"] <= steps["reconstruct"]["rms_before"] + 1e-9
    assert steps["surface"]["faces_removed"] > 0  # the Poisson cocoon was trimmed
    assert steps["blender"]["cameras"] == 6
    assert (out / "workspace" / "sparse" / "0").is_dir() and (out / "workspace" / "meshed-poisson.ply").is_file()
    assert json.loads((out / "summary.json").read_text())["steps"]["reconstruct"]["registered"] == 6


def test_glb_is_a_textured_model_blender_reads_back(pipeline_run, empty_blend):
    out, summary = pipeline_run
    bpy = empty_blend
    gltf = read_glb(out / "model.glb")
    pages = summary["steps"]["surface"]["texture_pages"]
    assert len(gltf["images"]) == pages and len(gltf["meshes"]) >= 1
    bpy.ops.import_scene.gltf(filepath=str(out / "model.glb"))
    meshes = [obj for obj in bpy.data.objects if obj.type == "MESH"]
    triangles = 0
    for obj in meshes:
        obj.data.calc_loop_triangles()
        triangles += len(obj.data.loop_triangles)
    assert triangles == summary["steps"]["blender"]["mesh_faces"]
    assert len([image for image in bpy.data.images if image.size[0] == 1024]) == pages
    # The photos' light is in the pages: a rough, non-metallic base colour, no shine of its own.
    assert len(gltf["materials"]) == pages
    for material in gltf["materials"]:
        pbr = material["pbrMetallicRoughness"]
        assert "baseColorTexture" in pbr and pbr.get("roughnessFactor", 1) == 1 and pbr.get("metallicFactor", 1) == 0


def test_blend_holds_cameras_points_and_the_recoloured_mesh(pipeline_run, empty_blend):
    out, summary = pipeline_run
    bpy = empty_blend
    bpy.ops.wm.open_mainfile(filepath=str(out / "model.blend"))
    roles = [obj.get("uw_role") for obj in bpy.data.objects]
    assert roles.count("camera") == 6 and roles.count("points") == 1 and roles.count("mesh") >= 1
    # One material for the model, its image the pages as UDIM tiles in order.
    pages = summary["steps"]["surface"]["texture_pages"]
    (material,) = {slot.material for obj in bpy.data.objects if obj.get("uw_role") == "mesh"
                   for slot in obj.material_slots}
    (image,) = [node.image for node in material.node_tree.nodes if node.type == "TEX_IMAGE"]
    assert image.source == "TILED"
    assert [(tile.number, tile.label) for tile in image.tiles] == [(1001 + k, f"page {k + 1}") for k in range(pages)]
    recolour = summary["steps"]["blender"]["recolour"]
    assert len(recolour["images"]) == summary["steps"]["surface"]["texture_pages"]
    assert sorted(Path(p).name for p in recolour["written"]) == sorted(recolour["images"])
    assert recolour["backups"] == [str(out / "workspace" / "textured" / "uw_recolour_backup")]
    assert (out / "workspace" / "textured" / "uw_recolour_backup").is_dir()


UW_OT_run_pipeline_arguments = ("images_dir", "out_dir", "enhance", "dense", "dense_quality", "trim", "recolour",
                                "mesh_depth", "page_size")


def test_operator_runs_the_chain_in_a_child_and_appends_the_model(pipeline_run, empty_blend, tmp_path):
    """The panel's operator: same chain, in a child process, result appended to the open scene.
    (Reuses the photos of the CLI run; the child writes its own output folder.)"""
    out, summary = pipeline_run
    bpy = empty_blend
    user_file = tmp_path / "user.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(user_file))
    saved = user_file.read_bytes()
    settings = bpy.context.scene.uw.pipeline
    before = {name: getattr(settings, name) for name in UW_OT_run_pipeline_arguments}
    ui_out = tmp_path / "ui_out"
    # Options as arguments only (issue 15): the panel's settings stay as they were.
    assert bpy.ops.uw.run_pipeline(images_dir=str(out / "enhanced"), out_dir=str(ui_out), enhance=False,
                                   recolour=False, mesh_depth=6, page_size="2048") == {"FINISHED"}
    assert {name: getattr(settings, name) for name in UW_OT_run_pipeline_arguments} == before
    roles = [obj.get("uw_role") for obj in bpy.context.scene.objects]
    assert roles.count("camera") == 6 and roles.count("mesh") >= 1
    assert bpy.context.scene.camera is not None and len(bpy.data.scenes) == 1
    # The CLI's files, and the user's own file neither saved nor renamed.
    assert sorted(p.name for p in ui_out.iterdir() if p.is_file()) == ["model.blend", "model.glb", "report.html",
                                                                       "summary.json"]
    # The report's Blender section as the CLI's: its stills, rendered in the model's own scene.
    report = (ui_out / "report.html").read_text()
    assert 'id="stage-blender"' in report and "report/render_trimmed.png" in report
    assert sorted(p.name for p in (ui_out / "report").glob("render_*.png")) == ["render_trimmed.png",
                                                                                 "render_untrimmed.png"]
    assert bpy.data.filepath == str(user_file) and user_file.read_bytes() == saved
    written = json.loads((ui_out / "summary.json").read_text())
    assert written["steps"]["blender"]["blend"] == str(ui_out / "model.blend")
    assert written["steps"]["blender"]["cameras"] == 6 and written["steps"]["surface"]["textured_mesh"]
    # model.blend holds the model alone, with its camera, and finds its textures from where it is.
    bpy.ops.wm.open_mainfile(filepath=str(ui_out / "model.blend"))
    roles = [obj.get("uw_role") for obj in bpy.data.objects]
    assert roles.count("camera") == 6 and roles.count("points") == 1 and roles.count("mesh") >= 1
    assert len(bpy.data.objects) == len(bpy.context.scene.objects) and bpy.context.scene.camera is not None
    from uw_addon.blender.textures import tile_path
    (pages,) = [image for image in bpy.data.images if Path(image.filepath).name.startswith("textured")]
    assert len(pages.tiles) == written["steps"]["surface"]["texture_pages"]
    files = [Path(tile_path(bpy.path.abspath(image.filepath), tile.number)) for image in bpy.data.images
             for tile in image.tiles]
    assert files and all(path.is_file() for path in files), files
    assert all(tile.size[0] > 0 for tile in pages.tiles)  # Blender loaded every tile from there


def test_a_failed_scene_build_leaves_the_scene_as_it_was(pipeline_run, empty_blend, tmp_path):
    """Cameras and points import first; when the textured mesh then fails, they go again."""
    from uw_addon.blender.scene import SceneError, build_scene
    from uw_addon.pipeline.stages import PipelineOptions
    from uw_addon.progress import Progress
    out, _ = pipeline_run
    bpy = empty_blend
    kinds = ("objects", "collections", "meshes", "cameras", "materials", "node_groups", "images", "actions")
    before = {kind: len(getattr(bpy.data, kind)) for kind in kinds}
    empty_obj = tmp_path / "empty.obj"
    empty_obj.write_text("# no geometry\n")
    with pytest.raises(SceneError, match="empty.obj"):
        build_scene(out / "workspace", empty_obj, PipelineOptions(), Progress())
    assert {kind: len(getattr(bpy.data, kind)) for kind in kinds} == before


def test_glb_export_keeps_the_users_selection(pipeline_run, empty_blend, tmp_path):
    from uw_addon.blender.scene import export_glb
    bpy = empty_blend
    bpy.ops.mesh.primitive_cube_add()
    cube = bpy.context.active_object
    bpy.ops.mesh.primitive_uv_sphere_add()
    sphere = bpy.context.active_object
    cube.select_set(True)  # the user's selection: both, sphere active
    export_glb([cube], tmp_path / "cube.glb")
    assert read_glb(tmp_path / "cube.glb")["meshes"][0]["name"] == cube.data.name
    assert set(bpy.context.selected_objects) == {cube, sphere}
    assert bpy.context.view_layer.objects.active == sphere


def test_report_opens_in_a_browser_with_every_picture_and_stage(pipeline_run, browser, tmp_path):
    """report.html of the run, in headless Chromium: each stage's section, every picture loaded
    (a PNG beside the page, by a relative path), nothing from elsewhere; a screenshot in tmp_path."""
    out, summary = pipeline_run
    browser.get((out / "report.html").as_uri())
    sections = browser.execute_script("return Array.from(document.querySelectorAll('section')).map(s => s.id)")
    assert sections == [f"stage-{name}" for name in summary["steps"]]
    images = browser.execute_script(
        "return Array.from(document.images).map(i => [i.getAttribute('src'), i.complete, i.naturalWidth,"
        " i.closest('section').id])")
    per_stage = {}
    for src, complete, width, section in images:
        assert complete and width > 0, f"{src} did not load"
        assert src.startswith("report/") and (out / src).is_file(), src
        per_stage[section] = per_stage.get(section, 0) + 1
    # 3 photos before/after; the model from above; 3 stills and the colour cast.
    assert per_stage == {"stage-enhance": 3, "stage-reconstruct": 1, "stage-blender": 4}, per_stage
    # Nothing the page could fetch from elsewhere: no script, style sheet or frame, no absolute URL.
    assert browser.execute_script("return document.querySelectorAll('script, link, iframe, object').length") == 0
    assert "http" not in browser.page_source and "//" not in "".join(src for src, *_ in images)
    assert "no picture" not in browser.page_source
    height = browser.execute_script("return document.body.scrollHeight")
    browser.set_window_size(1200, min(height + 100, 12000))
    assert browser.save_screenshot(str(tmp_path / "report.png"))


def test_stills_differ_where_the_model_did(pipeline_run):
    """The three stills are of the same view: trimming removed the cocoon (many pixels change),
    recolouring moved the colours (the mean b of the stills moves towards neutral, as the cast did)."""
    import cv2
    import numpy as np
    out, summary = pipeline_run
    stills = {name: cv2.imread(str(out / "report" / f"render_{name}.png"))
              for name in ("untrimmed", "trimmed", "recoloured")}
    assert len({still.shape for still in stills.values()}) == 1 and stills["trimmed"].shape[1] == 640
    changed = np.abs(stills["untrimmed"].astype(int) - stills["trimmed"]).max(axis=2) > 30
    assert changed.mean() > 0.05
    lab = {name: cv2.cvtColor(still, cv2.COLOR_BGR2LAB).astype(float) for name, still in stills.items()}
    covered = stills["trimmed"].max(axis=2) > 10  # the model, not the background
    cast = summary["steps"]["blender"]["recolour"]
    shift_b = np.mean(lab["recoloured"][..., 2][covered]) - np.mean(lab["trimmed"][..., 2][covered])
    assert np.sign(shift_b) == np.sign(cast["shift"][1]) and abs(shift_b) > 0.3 * abs(cast["shift"][1]), shift_b


STAGES_RUN = [name for name in STAGE_NAMES if name != "web"]  # a run without --web


def test_the_terminal_summary_gives_each_stage_its_figures_and_time_and_the_files(pipeline_run):
    from uw_addon.commands.pipeline import terminal_summary
    from uw_addon.progress import format_duration
    out, summary = pipeline_run
    steps = summary["steps"]
    lines = terminal_summary(summary).splitlines()
    assert len(lines) <= 25 and lines[0].startswith("pipeline done in ") and lines[0].endswith(str(out))
    stage_lines = {line.split()[0]: line for line in lines[1:] if line.startswith("  ") and line.split()[0] in steps}
    assert list(stage_lines) == STAGES_RUN
    for name, line in stage_lines.items():  # every stage's own time, the ones without a clock of their own too
        seconds = steps[name]["seconds"]
        assert (f"{seconds:.1f} s" if seconds < 60 else format_duration(seconds)) in line, line
    assert "6 photos enhanced" in stage_lines["enhance"]
    assert f"6/6 photos registered, {steps['reconstruct']['points']} points" in stage_lines["reconstruct"]
    assert f"{steps['dense']['depth_maps']} depth maps, {steps['dense']['fused_points']} fused points" \
        in stage_lines["dense"]
    assert f"{steps['surface']['faces_removed']} trimmed" in stage_lines["surface"]
    assert f"6 cameras, {steps['blender']['mesh_faces']} faces" in stage_lines["blender"]
    files = [line.split()[0] for line in lines[lines.index("files:") + 1:]]
    assert files == ["model.blend", "model.glb", "report.html", "summary.json"]  # no web variant asked for


def test_on_a_terminal_the_bar_names_each_stage_and_the_summary_ends_the_run(pipeline_run):
    from tests.helpers import run_cli_on_terminal
    out, summary = pipeline_run
    # The same run again: every stage is up to date, so this takes seconds.
    code, stdout, terminal = run_cli_on_terminal("pipeline", out.parent / "images", "--out", out, "--page-size",
                                                 "1024", "--pages", "1", "--mesh-depth", "7", "--json")
    assert code == 0, terminal[-3000:]
    assert last_json(stdout)["skipped"] == STAGES_RUN  # stdout: the JSON alone, as off a terminal
    for name in STAGES_RUN:  # the log's line on a line of its own, and the bar under the stage's name
        assert re.search(rf"(^|\r\x1b\[K)uw_addon pipeline: {name}: skipped, up to date[^\r]*\r\n", terminal), name
        assert re.search(rf"\r{name} +\[[#-]+\] +[\d.]+%  ETA [^\r]*{name}: up to date, skipped\x1b\[K", terminal), name
    screen = terminal[terminal.rindex("\x1b[K") + len("\x1b[K"):].split("\r\n")
    assert screen[0] == "" and screen[1].startswith("pipeline done in ") and len(screen) <= 27
    assert any(re.fullmatch(r"  reconstruct +up to date  6/6 photos registered.*", line) for line in screen)
    assert any(line.startswith("  model.glb ") for line in screen)
