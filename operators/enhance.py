"""Panel box and operators of the enhance stage.

The batch runs as ``python -m uw_addon enhance ...`` in a child process (the UI
never freezes, Esc cancels); the preview is one photo, made in-process and shown
in an Image Editor when there is a UI.
"""

from pathlib import Path

import bpy
from bpy.props import IntProperty, StringProperty

from ..uw_addon.enhance.batch import default_jobs
from ..uw_addon.enhance.options import EnhanceOptions, check_group_pattern
from ..uw_addon.enhance.preview import write_preview
from ..uw_addon.io.images import ImageError
from ..uw_addon.options import declared, panel_options, to_argv
from .arguments import fill_from_settings, option_properties, options_from_properties, with_arguments
from .jobs import JobOperator, child_process_work
from .preferences import default_output, log_path, preferences

LABEL = "Enhance Photos"
ICON = "IMAGE_DATA"
OUTPUT_SETTING = "output_dir"  # the panel's "open output folder" button



# The enhance options the panel shows (the rest take the core's defaults).
PANEL_OPTIONS = panel_options(EnhanceOptions)


class UW_PG_enhance(bpy.types.PropertyGroup):
    __annotations__ = {
        "input_dir": StringProperty(name="Photos", subtype="DIR_PATH", description="Folder of dive photos (never "
                                                                                   "modified)"),
        "output_dir": StringProperty(name="Output", subtype="DIR_PATH", description="Folder for the enhanced copies"),
        **option_properties(EnhanceOptions, PANEL_OPTIONS),
        # The panel's own: 0 takes the preferences' number of workers.
        "jobs": IntProperty(name="Workers", default=0, min=0, max=64,
                            description="Photos enhanced at once, one process each (1-64; 0: the preferences' "
                                        "Workers)"),
        "fpn_file": StringProperty(name="FPN File", subtype="FILE_PATH",
                                   description="Fixed-pattern-noise calibration (.npz, made by Calibrate Sensor "
                                               "Noise; empty: none subtracted)"),
        "preview_photo": StringProperty(name="Preview Photo", subtype="FILE_PATH",
                                        description="One photo to show before/after with its histograms"),
        "fpn_stops_dir": StringProperty(name="Stops", subtype="DIR_PATH",
                                        description="Flat-field images of a uniform surface: one sub-folder per "
                                                    "exposure stop, 2 or more stops"),
        "fpn_output": StringProperty(name="Write To", subtype="FILE_PATH",
                                     description="The .npz calibration file to write (then used as the FPN File)"),
    }


Settings = UW_PG_enhance


def _abs(path: str) -> str:
    return bpy.path.abspath(path) if path else ""


def _uses_pattern(s) -> bool:
    """Only then is the name pattern drawn, checked and passed (a hidden one never blocks a run)."""
    return s.method == "noise-aware" and s.group == "pattern"


def enhance_argv(s, workers=None) -> list:
    """The CLI's command line for settings ``s``; Workers 0 is ``workers`` (the preferences')."""
    options = options_from_settings(s)
    options.jobs = s.jobs or workers or default_jobs()
    options.fpn_file = _abs(s.fpn_file) or None
    names = [d.name for d in declared(EnhanceOptions) if d.name != "group_pattern" or _uses_pattern(s)]
    return ["enhance", _abs(s.input_dir), "--out", _abs(s.output_dir), *to_argv(options, names)]


def calibrate_fpn_argv(s) -> list:
    """The CLI's ``--make-fpn``: no photos, only the calibration. ``--out`` is required by
    the CLI but unused without photos; it is given the calibration file's folder."""
    npz = Path(_abs(s.fpn_output))
    return ["enhance", "--out", str(npz.parent), "--make-fpn", _abs(s.fpn_stops_dir), "--fpn", str(npz)]


def options_from_settings(s) -> EnhanceOptions:
    return options_from_properties(EnhanceOptions, s, PANEL_OPTIONS)


class UW_OT_enhance_images(JobOperator, bpy.types.Operator):
    """Enhance every photo of the input folder into the output folder (Esc cancels)"""

    bl_idname = "uw.enhance_images"
    bl_label = "Enhance Photos"
    bl_options = {"REGISTER"}

    def execute(self, context):
        s = fill_from_settings(self, context.scene.uw.enhance)
        if not s.output_dir:
            s.output_dir = default_output(context, "enhanced")
        if not s.input_dir or not s.output_dir:
            self.report({"ERROR"}, "Enhance: choose the photos folder and the output folder")
            return {"CANCELLED"}
        photos = Path(_abs(s.input_dir))
        if not photos.is_dir():
            problem = "is not a folder" if photos.exists() else "does not exist"
            self.report({"ERROR"}, f"Enhance: the photos folder {photos} {problem}")
            return {"CANCELLED"}
        self._photos = photos
        if _uses_pattern(s):
            try:
                check_group_pattern(s.group_pattern)
            except ValueError as error:
                self.report({"ERROR"}, f"Enhance: {error}")
                return {"CANCELLED"}
        argv = enhance_argv(s, preferences(context).workers)
        log = log_path(context, _abs(s.output_dir), "enhance")
        return self.start_job(context, child_process_work(argv, log), "Enhance photos")

    def finish(self, context, result):
        failed, written = result.get("failed", []), len(result.get("processed", []))
        for item in failed[:10]:
            self.report({"WARNING"}, item["error"])
        if not written:  # an error, as an empty folder is: nothing to reconstruct from
            self.report({"ERROR"}, f"Enhance: no photo written from {self._photos} ({len(failed)} failed)")
            return {"CANCELLED"}
        self.report({"WARNING"} if failed else {"INFO"},
                    f"Enhance: {written} written, {len(failed)} failed ({result.get('seconds', 0):.1f} s)")
        return {"FINISHED"}


class UW_OT_enhance_calibrate_fpn(JobOperator, bpy.types.Operator):
    """Fit the sensor's fixed-pattern noise from flat-field stops and write it as a .npz
    file, then use it as the FPN File (Esc cancels)"""

    bl_idname = "uw.enhance_calibrate_fpn"
    bl_label = "Calibrate Sensor Noise"
    bl_options = {"REGISTER"}

    def execute(self, context):
        s = fill_from_settings(self, context.scene.uw.enhance)
        if not s.fpn_stops_dir or not s.fpn_output:
            self.report({"ERROR"}, "Calibrate sensor noise: choose the stops folder and the file to write")
            return {"CANCELLED"}
        stops = Path(_abs(s.fpn_stops_dir))
        if not stops.is_dir():
            self.report({"ERROR"}, f"Calibrate sensor noise: the stops folder {stops} does not exist")
            return {"CANCELLED"}
        return self.start_job(context, child_process_work(calibrate_fpn_argv(s)), "Calibrate sensor noise")

    def finish(self, context, result):
        context.scene.uw.enhance.fpn_file = result["fpn"]
        self.report({"INFO"}, f"Sensor noise calibration written to {result['fpn']} (now the FPN File)")
        return {"FINISHED"}


class UW_OT_enhance_preview(bpy.types.Operator):
    """Before/after of one photo with its luminance histograms and the OTSU threshold, as a PNG"""

    bl_idname = "uw.enhance_preview"
    bl_label = "Preview"
    bl_options = {"REGISTER"}

    def execute(self, context):
        s = fill_from_settings(self, context.scene.uw.enhance)
        photo = _abs(s.preview_photo)
        if not photo:
            self.report({"ERROR"}, "Enhance preview: choose a photo")
            return {"CANCELLED"}
        folder = Path(_abs(s.output_dir) or bpy.app.tempdir).resolve()
        png = folder.with_name(folder.name + "_previews") / f"{Path(photo).stem}.png"
        try:
            write_preview(photo, png, options_from_settings(s))
        except (ImageError, ValueError, OSError) as error:
            self.report({"ERROR"}, f"Enhance preview: {error}")
            return {"CANCELLED"}
        image = bpy.data.images.load(str(png), check_existing=True)
        image.reload()
        _show_in_image_editor(context, image)
        self.report({"INFO"}, f"Preview written to {png}")
        return {"FINISHED"}


_ADAMS = ("method", "tile", "clip_limit", "use_mask", "mask_side", "strength")
with_arguments(UW_OT_enhance_images, UW_PG_enhance, ("input_dir", "output_dir", *PANEL_OPTIONS, "jobs", "fpn_file"))
with_arguments(UW_OT_enhance_calibrate_fpn, UW_PG_enhance, ("fpn_stops_dir", "fpn_output"))
with_arguments(UW_OT_enhance_preview, UW_PG_enhance, ("preview_photo", "output_dir", *_ADAMS))


def _show_in_image_editor(context, image):
    """Show ``image`` in an Image Editor of the current screen, or a new window's."""
    if bpy.app.background or context.window is None:
        return
    areas = [a for a in context.screen.areas if a.type == "IMAGE_EDITOR"]
    if not areas:
        bpy.ops.wm.window_new()
        areas = [bpy.context.window_manager.windows[-1].screen.areas[0]]
        areas[0].type = "IMAGE_EDITOR"
    areas[0].spaces.active.image = image


classes = (UW_PG_enhance, UW_OT_enhance_images, UW_OT_enhance_calibrate_fpn, UW_OT_enhance_preview)


def draw(layout, context):
    s = context.scene.uw.enhance
    layout.prop(s, "input_dir")
    layout.prop(s, "output_dir")
    layout.prop(s, "method")
    col = layout.column(align=True)
    if s.method == "adams":
        row = col.row(align=True)
        row.prop(s, "tile")
        row.prop(s, "clip_limit")
        col.prop(s, "strength")
    else:
        col.prop(s, "fpn_file")
        col.prop(s, "group")
        if s.group == "pattern":
            col.prop(s, "group_pattern")
    row = layout.row(align=True)
    row.prop(s, "preview_photo", text="")
    row.operator("uw.enhance_preview", icon="IMAGE_DATA")
    layout.operator("uw.enhance_images", icon="PLAY")


def draw_advanced(layout, context):
    s = context.scene.uw.enhance
    layout.prop(s, "suffix")
    layout.prop(s, "jobs")
    col = layout.column(align=True)
    if s.method == "adams":
        row = col.row(align=True)
        row.prop(s, "use_mask")
        sub = row.row(align=True)
        sub.enabled = s.use_mask
        sub.prop(s, "mask_side", text="")
    else:
        row = col.row(align=True)
        row.prop(s, "band")
        row.prop(s, "window")
        calibration = layout.column(align=True)
        calibration.label(text="Sensor Noise Calibration")
        calibration.prop(s, "fpn_stops_dir")
        calibration.prop(s, "fpn_output")
        calibration.operator("uw.enhance_calibrate_fpn", icon="FILE_TICK")
