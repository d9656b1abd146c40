"""Whole pipeline from the panel: photos to a textured, trimmed, recoloured model.

The native part of the chain (enhance, COLMAP, meshing, texturing: code that can
crash) runs as ``python -m uw_addon pipeline --until surface`` in a child process
(Blender's Python, which has no ``bpy``); the blender stage (the scene, the recolouring and
the files the CLI writes after it: ``model.blend``, ``model.glb``, ``summary.json``) then
runs here, on the main thread (``add_model``: the CLI's ``build_scene``), without saving
the user's open file, and keeps its stage record as the CLI's does. So the child's resume
sees that record (the recoloured pages are the blender stage's, not a changed surface), a
re-run with nothing changed runs no stage and brings the model in as it stands.

The run's options are the panel's settings over its config file (``--config``, the CLI's
TOML): the child gets them all as one TOML file, so what the panel shows, what the child
runs and what the stage states compare are one set of options. The box's stage rows show
each stage's state from the output folder's records (``uw_addon.resume.stage_states``),
read on Refresh and after each run, never while drawing.
"""

import dataclasses
import os
import tempfile
from pathlib import Path

import bpy

from ..uw_addon import config
from ..uw_addon.blender.scene import add_model
from ..uw_addon.pipeline import (blender_stage_options, clear_recolour_backup, resume_stages, run_stage,
                                 source_photos, write_summary)
from ..uw_addon.progress import Progress
from ..uw_addon.report import PICTURES, write_report
from ..uw_addon.resume import DONE, FAILED, NOT_RUN, STALE, Resume, source_stats, stage_states
from .arguments import fill_from_settings, with_arguments
from .jobs import JobOperator, child_process_work, report_error
from .reconstruct import DENSE_QUALITIES

LABEL = "Whole Pipeline"
ICON = "PLAY"
OUTPUT_SETTING = "out_dir"  # the panel's "open output folder" button


class UW_PG_pipeline(bpy.types.PropertyGroup):
    images_dir: bpy.props.StringProperty(name="Photos", subtype="DIR_PATH",
                                         description="Folder of survey photos")
    out_dir: bpy.props.StringProperty(name="Output", subtype="DIR_PATH",
                                      description="Folder for enhanced photos, the workspace, model.blend and model.glb")
    enhance: bpy.props.BoolProperty(name="Enhance", default=True, description="Adams local enhancement first")
    dense: bpy.props.BoolProperty(
        name="Dense Surface", default=True,
        description="Depth maps per photo, fused: the mesh gets the scene's real shape (off: the sparse points)")
    dense_quality: bpy.props.EnumProperty(name="Dense Quality", default="medium", items=DENSE_QUALITIES,
                                          description="Image scale and effort of the depth maps")
    trim: bpy.props.BoolProperty(name="Trim Cocoon", default=True,
                                 description="Delete the mesh's extrapolated faces far from the points")
    recolour: bpy.props.BoolProperty(name="Recolour Textures", default=True,
                                     description="Remove the global colour cast of the textures (grey world)")
    mesh_depth: bpy.props.IntProperty(name="Mesh Depth", default=9, min=5, max=13,
                                      description="Poisson octree depth, 5-13 (detail of the mesh; "
                                                  "each step about 4x the faces)")
    page_size: bpy.props.EnumProperty(
        name="Texture Size", default="4096", description="Side of each texture page, in pixels",
        items=[("2048", "2K", "2048 x 2048 pixels"), ("4096", "4K", "4096 x 4096 pixels"),
               ("8192", "8K", "8192 x 8192 pixels")])
    shading: bpy.props.EnumProperty(
        name="Shading", default="principled", description="The model's material",
        items=[("principled", "Principled", "The photos as base colour, lit by the scene's lights, no shine"),
               ("unlit", "Unlit", "The photos' own colours whatever the lights (KHR_materials_unlit in the "
                                  ".glb): what photogrammetry viewers show")])
    config_file: bpy.props.StringProperty(
        name="Config", subtype="FILE_PATH",
        description="TOML file of every stage's options (pipeline --write-config); the settings above "
                    "override it. Empty: the defaults")


Settings = UW_PG_pipeline

# Panel setting -> (config table, key): what loading a config fills and what the panel overrides,
# as the CLI's option of that name maps it (a switch's option is its "no_" one).
CONFIG_KEYS = {name: (config.CLI_KEYS.get(name) or config.CLI_KEYS[f"no_{name}"])[:2]
               for name in ("enhance", "dense", "dense_quality", "trim", "recolour", "mesh_depth", "page_size",
                            "shading")}


def run_settings(settings) -> dict:
    """{table: {key: value}} of a run: the defaults, the config file, the panel's settings
    (``settings``: the scene's, or an operator's copy of them). Raises ConfigError."""
    merged = config.defaults()
    if settings.config_file:
        merged = config.merge(merged, config.read_config(bpy.path.abspath(settings.config_file)))
    panel = {}
    for name, (table, key) in CONFIG_KEYS.items():
        value = getattr(settings, name)
        panel.setdefault(table, {})[key] = int(value) if name == "page_size" else value
    return config.merge(merged, panel)


def folders(settings):
    """(photos folder, output folder) of the settings, absolute; the output's default is
    ``uw_out`` beside the photos."""
    images = bpy.path.abspath(settings.images_dir)
    out = bpy.path.abspath(settings.out_dir) or (str(Path(images).resolve().parent / "uw_out") if images else "")
    return images, out


# The stage rows' cache: {output folder: (states, failures) or an error message}. Filled by
# Refresh and at the end of each run (in the job's thread: plain Python, no Blender data).
_states = {}
STATE_ICONS = {NOT_RUN: "RADIOBUT_OFF", DONE: "CHECKMARK", STALE: "FILE_REFRESH", FAILED: "CANCEL"}


def refresh_states(images, out, options) -> None:
    try:
        _states[out] = stage_states(out, options, images)
    except Exception as error:  # shown in the box in place of the rows
        _states[out] = f"{error or type(error).__name__}"


def _panel_run(settings):
    """(settings, options) of the panel's run: its stages up to the blender one (the child
    runs those before it, the blender stage runs here; the web variant is the CLI's)."""
    merged = config.merge(run_settings(settings), {"pipeline": {"blender": True, "web": False}})
    return merged, config.options_from_settings(merged)


CHILD_STAGES_END = "surface"  # the last stage the child runs; the blender stage runs here


class UW_OT_run_pipeline(JobOperator, bpy.types.Operator):
    """Enhance, reconstruct, mesh, trim, texture and recolour, then append the model"""

    bl_idname = "uw.run_pipeline"
    bl_label = "Run Whole Pipeline"
    bl_options = {"REGISTER", "UNDO"}
    no_redo_reason = "the chain runs for minutes and writes its output folder"

    only_stage: bpy.props.StringProperty(
        name="Only Stage", options={"SKIP_SAVE"},
        description="Run this stage alone, even when up to date (and an earlier stage first if it is not); "
                    "the later stages' files go, the model is not imported. Empty: every stage from the "
                    "first that is not up to date")

    def execute(self, context):
        settings = fill_from_settings(self, context.scene.uw.pipeline)
        images, out = folders(settings)
        if not images or not Path(images).is_dir():
            self.report({"ERROR"}, f"Photos: '{settings.images_dir}' is not a folder")
            return {"CANCELLED"}
        try:
            merged, options = _panel_run(settings)
        except (config.ConfigError, TypeError, ValueError) as error:
            self.report({"ERROR"}, f"Pipeline: {error}")
            return {"CANCELLED"}
        if self.only_stage == "blender":
            self.report({"ERROR"}, "Pipeline: the blender stage runs with Run Whole Pipeline (it imports the model)")
            return {"CANCELLED"}
        title = f"Pipeline: {self.only_stage}" if self.only_stage else "Pipeline"
        if self.refused_redo(title):  # before the options file is written
            return {"CANCELLED"}
        handle, options_file = tempfile.mkstemp(prefix="uw_pipeline_", suffix=".toml")
        os.close(handle)
        try:
            config.write_config(options_file, merged)
        except OSError as error:
            os.unlink(options_file)
            self.report({"ERROR"}, f"Pipeline: {options_file}: the run's options could not be written: {error}")
            return {"CANCELLED"}
        argv = ["pipeline", images, "--out", out, "--config", options_file]
        argv += ["--from", self.only_stage, "--until", self.only_stage] if self.only_stage else \
            ["--until", CHILD_STAGES_END]
        child = child_process_work(argv)

        def work(progress):
            try:
                return child(progress)
            finally:  # whatever the outcome: the options file goes, the stage rows show it
                os.unlink(options_file)
                refresh_states(images, out, options)

        self._rows = (images, out, options)
        return self.start_job(context, work, title)

    def finish(self, context, result):
        steps = result.get("steps", {})
        if self.only_stage:
            ran = [name for name in steps if name not in result.get("skipped", ())]
            self.report({"INFO"}, f"Pipeline: ran {', '.join(ran) or 'nothing'}; "
                                  f"Run Whole Pipeline imports the model")
            return {"FINISHED"}
        surface = steps.get("surface", {})
        if not surface.get("textured_mesh"):
            self.report({"ERROR"}, "Pipeline: finished without a textured mesh")
            return {"CANCELLED"}
        result.pop("stopped_after", None)  # the child's stop before the blender stage, not the run's
        try:
            scene = self._blender_stage(context, Path(surface["textured_mesh"]), result)
        finally:
            refresh_states(*self._rows)
        if scene is None:
            return {"CANCELLED"}
        for warning in scene["warnings"]:
            self.report({"WARNING"}, f"Pipeline: {warning}")
        # The child's figures with this step added: the summary.json the CLI writes.
        out = Path(result["out"])
        summary = {key: value for key, value in result.items() if key != "stage"}
        write_summary(out, summary)
        try:
            write_report(out, summary, list(steps))
        except Exception as error:  # the model is in; only the page is missing
            report_error(self, f"Pipeline: {out / 'report.html'} not written", error)
        reconstruct, blender = steps["reconstruct"], steps["blender"]
        files = ", ".join(blender[key] for key in ("blend", "glb") if key in blender) or "no file written"
        up_to_date = " (up to date)" if "blender" in result["skipped"] else ""
        self.report({"INFO"}, f"Pipeline: {reconstruct['registered']}/{reconstruct['images']} photos "
                              f"registered, {reconstruct['points']} points, {scene['mesh_faces']} faces; "
                              f"{files}{up_to_date}")
        return {"FINISHED"}

    def _blender_stage(self, context, textured, result):
        """The blender stage, resumed as the CLI's is: the model in the scene, with
        ``result["steps"]["blender"]`` its figures; None when it failed (reported)."""
        images, out, options = self._rows
        out = Path(out)
        resume = Resume(out, resume_stages(options), source_stats(source_photos(images, out)))
        if resume.skip("blender"):
            # Up to date: model.blend and the pages are as this stage left them (recoloured), so
            # the model comes in as it stands: not recoloured again, no file written.
            try:
                scene = add_model(out / "workspace", textured, out, dataclasses.replace(options, recolour=False),
                                  Progress(), context.scene, save=False)
            except Exception as error:
                report_error(self, f"Pipeline: the model in {out} was not imported", error)
                return None
            scene.pop("errors")
            result["steps"]["blender"] = resume.figures("blender")
            result["skipped"].append("blender")
            return scene

        def work():  # the report's pictures of this stage, as the CLI's blender stage makes them
            clear_recolour_backup(textured)
            return add_model(out / "workspace", textured, out, blender_stage_options(options, out), Progress(),
                             context.scene, renders=out / PICTURES)
        try:  # the record started, failed or (below) finished as the CLI's stage loop does it
            scene = run_stage(resume, "blender", out, work)
        except Exception as error:  # reported: Blender keeps running, the files stay on disk
            report_error(self, f"Pipeline: the model was made in {out} but not imported", error)
            return None
        errors = scene.pop("errors")
        for path, error in errors:
            report_error(self, f"Pipeline: the model is in the scene, but {path} was not written", error)
        if errors:
            resume.fail("blender", "; ".join(f"{path} not written: {error}" for path, error in errors))
        else:
            resume.finish("blender", scene)
        result["steps"]["blender"] = scene
        return scene


def draw(layout, context):
    settings = context.scene.uw.pipeline
    layout.prop(settings, "images_dir")
    layout.prop(settings, "out_dir")
    row = layout.row(align=True)
    row.prop(settings, "enhance", toggle=True)
    row.prop(settings, "trim", toggle=True)
    row.prop(settings, "recolour", toggle=True)
    row = layout.row(align=True)
    row.prop(settings, "dense")
    sub = row.row()
    sub.enabled = settings.dense
    sub.prop(settings, "dense_quality", text="")
    row = layout.row(align=True)
    row.prop(settings, "mesh_depth")
    row.prop(settings, "page_size", text="")
    row = layout.row(align=True)
    row.prop(settings, "config_file")
    row.operator(UW_OT_load_pipeline_config.bl_idname, text="", icon="FILEBROWSER")
    row.operator(UW_OT_save_pipeline_config.bl_idname, text="", icon="FILE_TICK")
    layout.operator(UW_OT_run_pipeline.bl_idname, icon="PLAY")
    draw_stages(layout.box(), settings)


def draw_advanced(layout, context):
    layout.prop(context.scene.uw.pipeline, "shading")


def draw_stages(layout, settings):
    """A row per stage, from the cache (Refresh reads the records): its state and a button
    that runs it alone."""
    row = layout.row()
    row.label(text="Stages")
    row.operator(UW_OT_refresh_pipeline_states.bl_idname, text="Refresh", icon="FILE_REFRESH")
    cached = _states.get(folders(settings)[1])
    if cached is None:
        layout.label(text="Refresh reads each stage's state from the output folder")
        return
    if isinstance(cached, str):
        layout.label(text=cached, icon="ERROR")
        return
    states, failures = cached
    for stage, state in states.items():
        row = layout.row()
        row.label(text=f"{stage}: {state}", icon=STATE_ICONS[state])
        if stage != "blender":  # that one runs here, after the child: Run Whole Pipeline
            run = row.operator(UW_OT_run_pipeline.bl_idname, text="", icon="PLAY")
            run.only_stage = stage
        if stage in failures:
            layout.label(text=failures[stage].splitlines()[0])  # a label holds one line


class UW_OT_refresh_pipeline_states(bpy.types.Operator):
    """Read each stage's state (not run, done, stale, failed) from the output folder's records, for the
    panel's settings"""

    bl_idname = "uw.refresh_pipeline_states"
    bl_label = "Refresh Stage States"

    def execute(self, context):
        settings = context.scene.uw.pipeline
        images, out = folders(settings)
        if not images or not Path(images).is_dir():
            self.report({"ERROR"}, f"Photos: '{settings.images_dir}' is not a folder")
            return {"CANCELLED"}
        try:
            options = _panel_run(settings)[1]
        except (config.ConfigError, TypeError, ValueError) as error:
            self.report({"ERROR"}, f"Pipeline: {error}")
            return {"CANCELLED"}
        refresh_states(images, out, options)
        for area in context.screen.areas if context.screen else ():
            area.tag_redraw()
        return {"FINISHED"}


class _ConfigFile:
    filepath: bpy.props.StringProperty(name="File", subtype="FILE_PATH", options={"SKIP_SAVE"},
                                       description="The pipeline's TOML config file")
    filter_glob: bpy.props.StringProperty(default="*.toml", options={"HIDDEN"},
                                          description="Files the file browser lists")

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = bpy.path.abspath(context.scene.uw.pipeline.config_file) or "pipeline.toml"
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}


class UW_OT_load_pipeline_config(_ConfigFile, bpy.types.Operator):
    """Load the pipeline's options from a TOML config (pipeline --write-config): the panel's settings
    from it, every other option from it at each run"""

    bl_idname = "uw.load_pipeline_config"
    bl_label = "Load Pipeline Config"

    def execute(self, context):
        settings = context.scene.uw.pipeline
        try:
            loaded = config.read_config(self.filepath)  # an unknown key or a wrong type: named, with its line
        except config.ConfigError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        for name, (table, key) in CONFIG_KEYS.items():
            if key not in loaded.get(table, {}):
                continue
            value = loaded[table][key]
            prop = settings.bl_rna.properties[name]
            if prop.type == "ENUM":
                choices = [item.identifier for item in prop.enum_items]
                if str(value) not in choices:
                    self.report({"WARNING"}, f"{self.filepath}: [{table}] {key} = {value}: the panel offers "
                                             f"{', '.join(choices)}; its {getattr(settings, name)} is used")
                    continue
                value = str(value)
            setattr(settings, name, value)
        settings.config_file = self.filepath
        self.report({"INFO"}, f"Pipeline options from {self.filepath}")
        return {"FINISHED"}


class UW_OT_save_pipeline_config(_ConfigFile, bpy.types.Operator):
    """Save every option of every stage (the panel's settings over its config file) as a TOML config that
    pipeline --config reads"""

    bl_idname = "uw.save_pipeline_config"
    bl_label = "Save Pipeline Config"

    def execute(self, context):
        import argparse

        from ..uw_addon.commands import pipeline as pipeline_command
        settings = context.scene.uw.pipeline
        try:
            merged = run_settings(settings)
        except config.ConfigError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        parser = argparse.ArgumentParser(add_help=False)
        pipeline_command.configure(parser)  # the command line's help: each key's comment
        try:
            config.write_config(self.filepath, merged, parser)
        except OSError as error:
            self.report({"ERROR"}, f"{self.filepath}: not written: {error}")
            return {"CANCELLED"}
        settings.config_file = self.filepath
        self.report({"INFO"}, f"Pipeline options saved as {self.filepath}")
        return {"FINISHED"}


with_arguments(UW_OT_run_pipeline, UW_PG_pipeline,
               ("images_dir", "out_dir", "enhance", "dense", "dense_quality", "trim", "recolour", "mesh_depth",
                "page_size", "shading", "config_file"))

classes = (UW_PG_pipeline, UW_OT_run_pipeline, UW_OT_refresh_pipeline_states, UW_OT_load_pipeline_config,
           UW_OT_save_pipeline_config)
