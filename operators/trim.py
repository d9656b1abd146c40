"""Trim Cocoon: preview the extrapolated faces around a mesh, then delete them.

Thin layer over :mod:`uw_addon.blender.trim`: read the scene on the main thread,
classify in the worker (:class:`JobOperator`), change the mesh in ``finish``.
Every operator here only changes the scene, in seconds: Adjust Last Operation (F9)
re-runs it with the changed arguments (a classification in the foreground).
"""

import bpy

from ..uw_addon.blender import trim as blender_trim
from ..uw_addon.options import panel_options
from ..uw_addon.trim import TrimOptions
from .arguments import fill_from_settings, option_properties, options_from_properties, with_arguments
from .jobs import JobOperator

LABEL = "Trim Cocoon"
ICON = "MOD_DECIM"



def _points_poll(self, obj):
    return blender_trim.is_point_cloud(obj)


class UW_PG_trim(bpy.types.PropertyGroup):
    points_object: bpy.props.PointerProperty(
        name="Points", type=bpy.types.Object, poll=_points_poll,
        description="Point cloud supporting the mesh (empty: the reconstruction's own, "
                    "a fused cloud first)")
    cameras: bpy.props.PointerProperty(
        name="Cameras", type=bpy.types.Collection,
        description="Collection of the cameras that saw the mesh (empty: the reconstruction's own; "
                    "cameras without an imported image size take the scene's render size)")
    max_edge_length: bpy.props.FloatProperty(
        name="Max Edge", default=0.0, min=0.0, unit="LENGTH",
        description="Remove Long Faces: faces with an edge longer than this go "
                    "(0: automatic, 4 × the median longest edge)")


PANEL_OPTIONS = panel_options(TrimOptions)
UW_PG_trim.__annotations__.update(option_properties(TrimOptions, PANEL_OPTIONS))
Settings = UW_PG_trim


def _settings(context):
    return context.scene.uw.trim


def _options(settings) -> TrimOptions:
    return options_from_properties(TrimOptions, settings, PANEL_OPTIONS)


def _target(operator, context, points=None):
    """(mesh object, points object or None), or None after reporting the problem."""
    try:
        obj, picked = blender_trim.check_target(context.active_object, context.selected_objects)
    except blender_trim.TrimSceneError as error:
        operator.report({"ERROR"}, str(error))
        return None
    return obj, picked or points or _settings(context).points_object


def _named(operator, kind, name):
    """``bpy.data.<kind>[name]``; None for no name; False after reporting a missing one."""
    if not name:
        return None
    found = getattr(bpy.data, kind).get(name)
    if found is None:
        operator.report({"ERROR"}, f"{operator.bl_label}: there is no {kind[:-1]} named '{name}'")
        return False
    return found


def _report_summary(operator, summary, verb):
    for warning in summary["warnings"]:
        operator.report({"WARNING"}, warning)
    operator.report({"INFO"}, f"{verb} {summary['faces_removed']} of {summary['faces_before']} faces "
                              f"({summary['area_removed_fraction']:.1%} of the area; "
                              f"criteria: {summary['mode']})")


class _TrimJob(JobOperator):
    """Shared by Preview and Apply: classify in the worker, then ``use_result``."""

    points_name: bpy.props.StringProperty(
        name="Points Object", options={"SKIP_SAVE"},
        description="Name of the point cloud supporting the mesh (empty: the panel's Points, else the "
                    "reconstruction's own)")
    cameras_name: bpy.props.StringProperty(
        name="Cameras Collection", options={"SKIP_SAVE"},
        description="Name of the collection of the cameras that saw the mesh (empty: the panel's Cameras, "
                    "else the reconstruction's own)")

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.type == "MESH"

    def execute(self, context):
        settings = fill_from_settings(self, _settings(context))
        points, cameras = _named(self, "objects", self.points_name), _named(self, "collections", self.cameras_name)
        if points is False or cameras is False:
            return {"CANCELLED"}
        target = _target(self, context, points)
        if target is None:
            return {"CANCELLED"}
        obj, points = target
        if len(obj.data.polygons) == 0:
            self.report({"WARNING"}, f"'{obj.name}' has no faces: nothing to trim")
            return {"CANCELLED"}
        self._object_name = obj.name
        if self.reuse_preview(obj):
            return self.finish(context, None)
        try:
            cameras = cameras or _settings(context).cameras
            picked = list(cameras.all_objects) if cameras else None
            data = blender_trim.gather(obj, points, settings.use_cameras, picked)
        except blender_trim.TrimSceneError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        options = _options(settings)
        return self.start_job(context, lambda progress: blender_trim.classify(data, options, progress),
                              self.bl_label)

    def reuse_preview(self, obj):
        return False

    def finish(self, context, result):
        obj = bpy.data.objects.get(self._object_name)
        if obj is None:
            self.report({"ERROR"}, "the mesh is gone")
            return {"CANCELLED"}
        try:
            return self.use_result(context, obj, result)
        except blender_trim.TrimSceneError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}


class UW_OT_trim_preview(_TrimJob, bpy.types.Operator):
    """Mark the cocoon of the active mesh: a face selection and the "uw_cocoon" face attribute"""

    bl_idname = "uw.trim_preview"
    bl_label = "Preview Cocoon"
    bl_options = {"REGISTER", "UNDO"}

    def use_result(self, context, obj, result):
        blender_trim.write_preview(obj, result)
        summary = result.summary()
        summary["faces_removed"] = int(result.cocoon.sum())
        _report_summary(self, summary, "Marked")
        return {"FINISHED"}


class UW_OT_trim_apply(_TrimJob, bpy.types.Operator):
    """Delete the cocoon faces of the active mesh (those of the last preview, else found now)"""

    bl_idname = "uw.trim_apply"
    bl_label = "Apply Trim"
    bl_options = {"REGISTER", "UNDO"}

    def reuse_preview(self, obj):
        self._preview = blender_trim.preview_mask(obj)
        return self._preview is not None

    def use_result(self, context, obj, result):
        if result is None:  # the preview's marks
            count = blender_trim.delete_faces(obj, self._preview, blender_trim.preview_reference(obj))
            self.report({"INFO"}, f"Deleted the {count} faces of the preview")
            return {"FINISHED"}
        blender_trim.apply_result(obj, result)
        _report_summary(self, result.summary(), "Deleted")
        return {"FINISHED"}


class _DeleteOperator:
    """A direct deletion on the active mesh: subclasses give ``plan(obj, settings)`` (a
    :class:`blender_trim.FaceDeletion` and the report's words). One that would take more
    than half of the mesh asks first from the panel, and from a script deletes only with
    ``allow_large_removal``."""

    bl_options = {"REGISTER", "UNDO"}
    argument_names = ()

    allow_large_removal: bpy.props.BoolProperty(
        name="Allow Large Removal", default=False, options={"SKIP_SAVE"},
        description="Delete even when more than half of the mesh's faces or area would go "
                    "(the panel asks first)")

    @classmethod
    def poll(cls, context):
        return _TrimJob.poll(context)

    def _planned(self, context):
        """(object, deletion, words), or None after reporting the problem."""
        target = _target(self, context)
        if target is None:
            return None
        obj = target[0]
        deletion, words = self.plan(obj, fill_from_settings(self, _settings(context)))
        return obj, deletion, words

    def invoke(self, context, event):
        planned = self._planned(context)
        if planned is None:
            return {"CANCELLED"}
        obj, deletion, words = planned
        if deletion.is_large and not self.allow_large_removal:
            self.allow_large_removal = True  # confirming is the permission
            return context.window_manager.invoke_confirm(
                self, event, title=f"{self.bl_label}: more than half of '{obj.name}'",
                message=f"Delete {deletion.describe()} {words}?", confirm_text="Delete", icon="WARNING")
        return self._delete(obj, deletion, words)

    def execute(self, context):
        planned = self._planned(context)
        if planned is None:
            return {"CANCELLED"}
        return self._delete(*planned)

    def _delete(self, obj, deletion, words):
        if deletion.is_large and not self.allow_large_removal:
            self.report({"ERROR"}, f"{self.bl_label}: nothing deleted: it would delete {deletion.describe()} "
                                   f"of '{obj.name}' {words}, more than half (confirm it in the panel, or "
                                   "run it with allow_large_removal=True)")
            return {"CANCELLED"}
        count = blender_trim.delete_faces(obj, deletion.mask)
        self.report({"INFO"}, f"Deleted {count} faces {words}")
        return {"FINISHED"}


class UW_OT_trim_keep_largest(_DeleteOperator, bpy.types.Operator):
    """Delete every face outside the largest connected piece of the active mesh (pieces are
    connected where they touch in space, across UV seams)"""

    bl_idname = "uw.trim_keep_largest"
    bl_label = "Keep Largest Piece"

    def plan(self, obj, settings):
        return blender_trim.outside_largest_piece(obj), "outside the largest piece"


class UW_OT_trim_long_faces(_DeleteOperator, bpy.types.Operator):
    """Delete the faces of the active mesh with an edge longer than Max Edge"""

    bl_idname = "uw.trim_long_faces"
    bl_label = "Remove Long Faces"

    def plan(self, obj, settings):
        deletion, length = blender_trim.long_polygons(obj, settings.max_edge_length)
        return deletion, f"with an edge longer than {length:.4g}"


for _operator in (UW_OT_trim_preview, UW_OT_trim_apply):
    with_arguments(_operator, UW_PG_trim, ("far_spacing", "use_cameras"))
with_arguments(UW_OT_trim_long_faces, UW_PG_trim, ("max_edge_length",))
classes = (UW_PG_trim, UW_OT_trim_preview, UW_OT_trim_apply, UW_OT_trim_keep_largest,
           UW_OT_trim_long_faces)


def draw(layout, context):
    settings = _settings(context)
    row = layout.row(align=True)
    row.prop(settings, "far_spacing")
    row.prop(settings, "use_cameras", text="Cameras")
    row = layout.row(align=True)
    row.operator(UW_OT_trim_preview.bl_idname, icon="HIDE_OFF")
    row.operator(UW_OT_trim_apply.bl_idname, icon="TRASH")
    layout.operator(UW_OT_trim_keep_largest.bl_idname, icon="STICKY_UVS_LOC")
    row = layout.row(align=True)
    row.operator(UW_OT_trim_long_faces.bl_idname, icon="FULLSCREEN_EXIT")
    row.prop(settings, "max_edge_length", text="")


def draw_advanced(layout, context):
    settings = _settings(context)
    layout.prop(settings, "points_object")
    layout.prop(settings, "cameras")
