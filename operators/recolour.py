"""Panel box and operators of the recolour stage: global grey world over the selected objects' textures."""

import bpy

from ..uw_addon.blender.textures import apply_results, gather, restore_objects, run_core
from ..uw_addon.options import panel_options
from ..uw_addon.recolour.options import RecolourError, RecolourOptions
from .arguments import fill_from_settings, option_properties, options_from_properties, with_arguments
from .jobs import JobOperator

LABEL = "Recolour Textures"
ICON = "COLOR"


PANEL_OPTIONS = panel_options(RecolourOptions)


class UW_PG_recolour(bpy.types.PropertyGroup):
    __annotations__ = {
        **option_properties(RecolourOptions, PANEL_OPTIONS),
        "picture": bpy.props.StringProperty(name="Picture", subtype="FILE_PATH", default="",
                                            description="Optional PNG with before/after swatches and a/b "
                                                        "histograms"),
    }


Settings = UW_PG_recolour


def _selected_meshes(context):
    return [o for o in context.selected_objects if o.type == "MESH"]


def _options(settings) -> RecolourOptions:
    picture = bpy.path.abspath(settings.picture) if settings.picture else None
    return options_from_properties(RecolourOptions, settings, PANEL_OPTIONS, base=RecolourOptions(picture=picture))


class UW_OT_recolour_textures(JobOperator, bpy.types.Operator):
    """Remove the global colour cast of the selected objects' base-colour textures, in place
    (one grey-world estimate over all of them). The originals are backed up first: Undo cannot
    bring files back, use Restore Textures"""

    bl_idname = "uw.recolour_textures"
    bl_label = "Recolour Textures"
    bl_options = {"REGISTER", "UNDO"}
    # Undo brings the images back in Blender but not their files: a redo would recolour the
    # recoloured files again.
    no_redo_reason = "the texture files changed in place (Restore Textures brings them back)"

    @classmethod
    def poll(cls, context):
        return bool(_selected_meshes(context))

    def execute(self, context):
        options = _options(fill_from_settings(self, context.scene.uw.recolour))
        try:
            self._gathered = gather(_selected_meshes(context), options)
        except RecolourError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        if not self._gathered.pages:
            problems = self._gathered.warnings + [f"{n}: {r}" for n, r in self._gathered.skipped]
            self.report({"ERROR"}, "No texture images to recolour: " + "; ".join(problems or ["none found"]))
            return {"CANCELLED"}
        gathered = self._gathered  # packed images are backed up in finish (main thread), if written
        return self.start_job(context, lambda progress: run_core(gathered, options, progress),
                              "Recolour textures")

    def finish(self, context, result):
        apply_results(self._gathered, result)
        for warning in result.warnings:
            self.report({"WARNING"}, warning)
        for name, reason in result.skipped:
            self.report({"WARNING"}, f"skipped {name}: {reason}")
        if not result.written:  # already neutral: a warning above says so
            return {"FINISHED"}
        a, b = result.cast_before
        da, db = result.shift
        self.report({"INFO"}, f"Recoloured {len(result.written)} texture(s): cast a={a:+.2f} b={b:+.2f}, "
                              f"shift a={da:+.2f} b={db:+.2f}, now a={result.cast_after[0]:+.2f} "
                              f"b={result.cast_after[1]:+.2f}. Undo cannot bring the files back: "
                              f"use Restore Textures (backup: {', '.join(result.backups) or 'in the .blend'})")
        return {"FINISHED"}


class UW_OT_restore_textures(bpy.types.Operator):
    """Put the selected objects' original textures back, byte for byte, from the recolour backup"""

    bl_idname = "uw.restore_textures"
    bl_label = "Restore Textures"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        return bool(_selected_meshes(context))

    def execute(self, context):
        try:
            summary = restore_objects(_selected_meshes(context))
        except (RecolourError, OSError) as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        for warning in summary["warnings"]:
            self.report({"WARNING"}, warning)
        for failure in summary["failed"]:
            self.report({"WARNING"}, f"{failure['image']}: {failure['reason']}")
        self.report({"INFO"}, f"Restored {len(summary['restored'])} texture(s), "
                              f"{len(summary['unchanged'])} already original")
        return {"FINISHED"} if not summary["failed"] else {"CANCELLED"}


with_arguments(UW_OT_recolour_textures, UW_PG_recolour, (*PANEL_OPTIONS, "picture"))
classes = (UW_PG_recolour, UW_OT_recolour_textures, UW_OT_restore_textures)


def draw(layout, context):
    settings = context.scene.uw.recolour
    layout.prop(settings, "strength")
    row = layout.row(align=True)
    row.operator(UW_OT_recolour_textures.bl_idname, icon="COLOR")
    row.operator(UW_OT_restore_textures.bl_idname, icon="LOOP_BACK")
    layout.label(text="Files change in place; Undo cannot restore them", icon="INFO")


def draw_advanced(layout, context):
    settings = context.scene.uw.recolour
    column = layout.column(align=True)
    column.prop(settings, "erode_px")
    column.prop(settings, "use_otsu")
    column.prop(settings, "picture")
