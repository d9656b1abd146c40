"""The Whole Pipeline box in background Blender: each stage's state from the output folder's
records, a stage run alone, and the pipeline's TOML config loaded and saved from the panel."""

import json

import pytest

from tests.helpers import last_json, run_cli
from tests.blender.recording_layout import drawn

# A short real run (about 20 s): six small photos, no depth maps, a coarse mesh.
CLI_OPTIONS = ("--no-dense", "--mesh-depth", "6", "--page-size", "2048")


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory, pool_small):
    """The pipeline run by the CLI with a config it wrote: (photos, output folder, config)."""
    import shutil
    folder = tmp_path_factory.mktemp("panel")
    photos = folder / "images"
    photos.mkdir()
    for path in sorted(pool_small.glob("*.jpg"))[:6]:
        shutil.copy(path, photos / path.name)
    toml, out = folder / "run.toml", folder / "out"
    assert run_cli("pipeline", *CLI_OPTIONS, "--write-config", toml, timeout=120).returncode == 0
    result = run_cli("pipeline", photos, "--out", out, "--config", toml, "--no-blender", "--json", timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert last_json(result.stdout)["skipped"] == []
    return photos, out, toml


def stage_rows(bpy):
    """The box's stage rows as drawn: [label text]."""
    rows = drawn(bpy.types.UW_PT_pipeline, bpy.context)
    start = [row.get("identifier") for row in rows].index("uw.refresh_pipeline_states")
    return [row["text"] for row in rows[start + 1:] if row["kind"] == "label"]


@pytest.mark.slow
def test_states_after_a_run_stale_after_an_option_change_then_one_stage_run(empty_blend, cli_run):
    bpy = empty_blend
    photos, out, toml = cli_run
    settings = bpy.context.scene.uw.pipeline
    settings.images_dir, settings.out_dir = str(photos), str(out)
    assert bpy.ops.uw.load_pipeline_config(filepath=str(toml)) == {"FINISHED"}
    assert (settings.dense, settings.mesh_depth, settings.page_size) == (False, 6, "2048")
    assert stage_rows(bpy) == ["Refresh reads each stage's state from the output folder"]  # nothing read yet
    assert bpy.ops.uw.refresh_pipeline_states() == {"FINISHED"}
    assert stage_rows(bpy) == ["enhance: done", "reconstruct: done", "surface: done", "blender: not run"]

    settings.mesh_depth = 7  # the surface stage's option: it would run again
    assert stage_rows(bpy)[2] == "surface: done"  # drawing reads no records
    assert bpy.ops.uw.refresh_pipeline_states() == {"FINISHED"}
    assert stage_rows(bpy) == ["enhance: done", "reconstruct: done", "surface: stale", "blender: not run"]

    # Its row's button: that stage alone, in the child; the rows follow without a Refresh.
    objects = len(bpy.data.objects)
    assert bpy.ops.uw.run_pipeline(only_stage="surface") == {"FINISHED"}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped"] == ["enhance", "reconstruct"] and summary["stopped_after"] == "surface"
    assert json.loads((out / "stage_records" / "surface.json").read_text())["options"]["mesh"]["depth"] == 7
    assert len(bpy.data.objects) == objects  # a stage alone imports no model
    assert stage_rows(bpy) == ["enhance: done", "reconstruct: done", "surface: done", "blender: not run"]

    settings.mesh_depth = 6
    bpy.ops.uw.refresh_pipeline_states()
    assert stage_rows(bpy)[2] == "surface: stale"

    # The whole run: the child has nothing left to run; the blender stage (import, recolour in
    # place, model.blend and .glb) runs here and keeps its record, which vouches for the pages it
    # recoloured: every stage is done after it.
    settings.mesh_depth = 7
    assert bpy.ops.uw.run_pipeline() == {"FINISHED"}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped"] == ["enhance", "reconstruct", "surface"] and "stopped_after" not in summary
    assert summary["steps"]["blender"]["recolour"]["written"]
    meshes = [obj.get("uw_role") for obj in bpy.data.objects].count("mesh")
    assert meshes >= 1
    assert stage_rows(bpy) == ["enhance: done", "reconstruct: done", "surface: done", "blender: done"]

    # Again, nothing changed: no stage runs, the model comes in as it stands (not recoloured again).
    blend = (out / "model.blend").stat().st_mtime_ns
    pages = {path: path.stat().st_mtime_ns for path in (out / "workspace" / "textured").glob("textured.1*.png")}
    assert bpy.ops.uw.run_pipeline() == {"FINISHED"}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped"] == ["enhance", "reconstruct", "surface", "blender"]
    assert [obj.get("uw_role") for obj in bpy.data.objects].count("mesh") == 2 * meshes
    assert (out / "model.blend").stat().st_mtime_ns == blend
    assert pages and {path: path.stat().st_mtime_ns for path in pages} == pages
    assert stage_rows(bpy) == ["enhance: done", "reconstruct: done", "surface: done", "blender: done"]


def test_a_stage_that_fails_shows_failed_with_its_error(empty_blend, tmp_path):
    bpy = empty_blend
    photos = tmp_path / "images"
    photos.mkdir()
    (photos / "a.jpg").write_text("not a photo")
    settings = bpy.context.scene.uw.pipeline
    (tmp_path / "out").mkdir()  # an earlier run's (a run into a folder of its own making leaves none of it behind)
    settings.images_dir, settings.out_dir, settings.dense = str(photos), str(tmp_path / "out"), False
    with pytest.raises(RuntimeError, match="no photo could be enhanced"):  # reported; Blender keeps running
        bpy.ops.uw.run_pipeline()
    rows = stage_rows(bpy)  # the run refreshed them, success or not
    assert rows[0] == "enhance: failed" and "a.jpg: not a JPEG" in rows[1]
    assert rows[2:] == ["reconstruct: not run", "surface: not run", "blender: not run"]


PANEL_VALUES = {"enhance": False, "dense": True, "dense_quality": "low", "trim": False, "recolour": False,
                "mesh_depth": 7, "page_size": "8192"}


def test_a_config_saved_from_the_panel_loads_into_a_fresh_scene(empty_blend, tmp_path):
    from uw_addon.pipeline import config
    bpy = empty_blend
    settings = bpy.context.scene.uw.pipeline
    for name, value in PANEL_VALUES.items():
        setattr(settings, name, value)
    toml = tmp_path / "panel.toml"
    assert bpy.ops.uw.save_pipeline_config(filepath=str(toml)) == {"FINISHED"}
    written = config.read_config(toml)  # what the CLI's --config reads
    assert written["mesh"]["depth"] == 7 and written["texture"]["page_size"] == 8192
    assert written["pipeline"]["trim"] is False and written["dense"]["quality"] == "low"
    bpy.ops.wm.read_homefile(use_empty=True)
    settings = bpy.context.scene.uw.pipeline
    assert settings.mesh_depth == 9 and settings.config_file == ""  # a fresh scene's defaults
    assert bpy.ops.uw.load_pipeline_config(filepath=str(toml)) == {"FINISHED"}
    assert {name: getattr(settings, name) for name in PANEL_VALUES} == PANEL_VALUES
    assert settings.config_file == str(toml)


def test_a_config_the_cli_wrote_loads_into_the_panel_with_its_other_options(empty_blend, tmp_path):
    from uw_photogrammetry.operators.pipeline import run_settings
    bpy = empty_blend
    toml = tmp_path / "cli.toml"
    result = run_cli("pipeline", "--no-enhance", "--no-trim", "--dense-quality", "high", "--mesh-depth", "8",
                     "--page-size", "2048", "--matcher", "sequential", "--write-config", toml, timeout=120)
    assert result.returncode == 0, result.stderr
    assert bpy.ops.uw.load_pipeline_config(filepath=str(toml)) == {"FINISHED"}
    settings = bpy.context.scene.uw.pipeline
    assert (settings.enhance, settings.trim, settings.dense_quality, settings.mesh_depth, settings.page_size) == (
        False, False, "high", 8, "2048")
    # An option with no panel setting comes from the file at each run.
    assert run_settings(settings)["reconstruct"]["matcher"] == "sequential"


def test_a_config_with_an_unknown_key_is_refused_naming_the_key_and_line(empty_blend, tmp_path):
    bpy = empty_blend
    toml = tmp_path / "typo.toml"
    toml.write_text('[mesh]\npoint_weight = 1.0\ndpeth = 7\n')
    with pytest.raises(RuntimeError, match=rf"{tmp_path}/typo.toml:3: unknown key in \[mesh\] 'dpeth'"):
        bpy.ops.uw.load_pipeline_config(filepath=str(toml))
    settings = bpy.context.scene.uw.pipeline
    assert settings.mesh_depth == 9 and settings.config_file == ""
