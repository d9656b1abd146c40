"""Whole pipeline from the panel: photos to a textured, trimmed, recoloured model.

The native part of the chain (enhance, COLMAP, meshing, texturing: code that can crash) runs
as ``python -m uw_addon pipeline --until surface`` in a child process; then the same stage
loop as the CLI's (``uw_addon.pipeline.run.run_pipeline``) runs here, on the main thread, with
Blender's open scene: the stages before the blender stage are up to date, and the blender
stage puts the model into the scene, keeping its record as the CLI's does.

The run's options are the panel's settings over its config file (``--config``, the CLI's
TOML): the child gets them all as one TOML file, so what the panel shows, what the child runs
and what the stage states compare are one set of options.
"""

import os
import tempfile
from pathlib import Path

import bpy

from ..uw_addon.pipeline import config
from ..uw_addon.pipeline.errors import PipelineError
from ..uw_addon.pipeline.resume import DONE, FAILED, NOT_RUN, STALE
from ..uw_addon.pipeline.run import check_options, run_pipeline, stage_states
from ..uw_addon.progress import Progress
from .arguments import fill_from_settings, option_properties, property_value, with_arguments
from .jobs import JobOperator, child_process_work, report_error

LABEL = "Whole Pipeline"
ICON = "PLAY"
OUTPUT_SETTING = "out_dir"  # the panel's "open output folder" button


# Panel setting -> (config table, key): the options the panel shows, what loading a config fills
# and what the panel overrides.
CONFIG_KEYS = {"enhance": ("pipeline", "enhance"), "dense": ("pipeline", "dense"),
               "dense_quality": ("dense", "quality"), "trim": ("pipeline", "trim"),
               "recolour": ("pipeline", "recolour"), "mesh_depth": ("mesh", "depth"),
               "page_size": ("texture", "page_size"), "shading": ("pipeline", "shading")}


class UW_PG_pipeline(bpy.types.PropertyGroup):
    __annotations__ = {
        "images_dir": bpy.props.StringProperty(name="Photos", subtype="DIR_PATH",
                                               description="Folder of survey photos"),
        "out_dir": bpy.props.StringProperty(
            name="Output", subtype="DIR_PATH",
            description="Folder for enhanced photos, the workspace, model.blend and model.glb"),
        **{name: prop for name, (table, key) in CONFIG_KEYS.items()
           for name, prop in option_properties(config.SECTIONS_BY_TABLE[table], (name,), {name: key}).items()},
        "config_file": bpy.props.StringProperty(
            name="Config", subtype="FILE_PATH",
            description="TOML file of every stage's options (pipeline --write-config); the settings above "
                        "override it. Empty: the defaults"),
    }


Settings = UW_PG_pipeline


def run_settings(settings) -> dict:
    """{table: {key: value}} of a run: the defaults, the config file, the panel's settings
    (``settings``: the scene's, or an operator's copy of them). Raises ConfigError."""
    merged = config.defaults()
    if settings.config_file:
        merged = config.merge(merged, config.read_config(bpy.path.abspath(settings.config_file)))
    panel = {}
    for name, (table, key) in CONFIG_KEYS.items():
        value = getattr(settings, name)
        panel.setdefault(table, {})[key] = property_value(config.keys(table)[key], value)
    return config.merge(merged, config.check_settings(panel, "the panel"))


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
    options = config.options_from_settings(merged)
    check_options(options)  # the whole run's options, before the child starts
    return merged, options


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
        except (config.ConfigError, PipelineError, TypeError, ValueError) as error:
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
        images, out, options = self._rows
        try:  # the CLI's stage loop, here: the earlier stages up to date, the blender stage into this scene
            summary = run_pipeline(images, out, options, Progress(), scene=context.scene)
        except Exception as error:  # reported: Blender keeps running, the files stay on disk
            report_error(self, f"Pipeline: the model was made in {out} but not imported", error)
            return {"CANCELLED"}
        finally:
            refresh_states(*self._rows)
        steps = summary["steps"]
        reconstruct, blender = steps["reconstruct"], steps["blender"]
        for warning in blender.get("warnings", ()):
            self.report({"WARNING"}, f"Pipeline: {warning}")
        for error in summary.get("errors", ()):
            self.report({"ERROR"}, f"Pipeline: the model is in the scene, but {error}")
        files = ", ".join(blender[key] for key in ("blend", "glb") if key in blender) or "no file written"
        up_to_date = " (up to date)" if "blender" in summary["skipped"] else ""
        self.report({"INFO"}, f"Pipeline: {reconstruct['registered']}/{reconstruct['images']} photos "
                              f"registered, {reconstruct['points']} points, {blender.get('mesh_faces')} faces; "
                              f"{files}{up_to_date}")
        return {"FINISHED"}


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
        except (config.ConfigError, PipelineError, TypeError, ValueError) as error:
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
        settings = context.scene.uw.pipeline
        try:
            merged = run_settings(settings)
        except config.ConfigError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        try:
            config.write_config(self.filepath, merged)
        except OSError as error:
            self.report({"ERROR"}, f"{self.filepath}: not written: {error}")
            return {"CANCELLED"}
        settings.config_file = self.filepath
        self.report({"INFO"}, f"Pipeline options saved as {self.filepath}")
        return {"FINISHED"}


with_arguments(UW_OT_run_pipeline, UW_PG_pipeline, ("images_dir", "out_dir", *CONFIG_KEYS, "config_file"))

classes = (UW_PG_pipeline, UW_OT_run_pipeline, UW_OT_refresh_pipeline_states, UW_OT_load_pipeline_config,
           UW_OT_save_pipeline_config)
