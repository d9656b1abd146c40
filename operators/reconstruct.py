"""Reconstruct: photos to a COLMAP workspace, in a child process (a COLMAP crash
stays an error message; Blender keeps running). Thin: settings -> options -> the
``reconstruct`` command line (:func:`uw_addon.commands.reconstruct.to_argv`)."""

import dataclasses

import bpy

from ..uw_addon.commands.reconstruct import dense_argv, to_argv
from ..uw_addon.io.workspace import WorkspaceError, locate
from ..uw_addon.reconstruct.reproj_filter import FilterOptions
from ..uw_addon.dense.stage import DenseOptions
from ..uw_addon.options import panel_options
from ..uw_addon.reconstruct.sfm import ReconstructOptions
from .arguments import fill_from_settings, option_properties, options_from_properties, with_arguments
from .jobs import JobOperator, child_process_work
from .preferences import default_output, log_path

LABEL = "Reconstruct"
ICON = "CAMERA_DATA"
OUTPUT_SETTING = "workspace_dir"  # the panel's "open output folder" button



class UW_PG_reconstruct(bpy.types.PropertyGroup):
    images_dir: bpy.props.StringProperty(
        name="Photos", subtype="DIR_PATH", description="Folder of photos (sub-folders included)")
    workspace_dir: bpy.props.StringProperty(
        name="Workspace", subtype="DIR_PATH",
        description="COLMAP workspace to write (database.db, sparse/0, dense/)")
    dense: bpy.props.BoolProperty(
        name="Dense Surface", default=True,
        description="Then depth maps per photo, fused into a dense cloud, and its Poisson mesh "
                    "(needs Undistort; the surface's real shape, at minutes per hundred photos)")
    import_after: bpy.props.BoolProperty(
        name="Import When Done", default=True,
        description="Import the model into the scene when the reconstruction finishes")
    last_summary: bpy.props.StringProperty(name="Last Result", default="",
                                           description="Figures of the last reconstruction (read only)")


# The panel's reconstruct and filter options (property -> field where the names differ).
PANEL_OPTIONS = panel_options(ReconstructOptions)
FILTER_OPTIONS = {"max_reproj_error": "max_error", "filter_rounds": "max_rounds",
                  "filter_min_fraction": "min_removed_fraction", "min_observations": "min_observations_per_image"}
UW_PG_reconstruct.__annotations__.update({
    **option_properties(ReconstructOptions, PANEL_OPTIONS),
    **option_properties(FilterOptions, FILTER_OPTIONS, FILTER_OPTIONS),
    **option_properties(DenseOptions, ("dense_quality",), {"dense_quality": "quality"})})
Settings = UW_PG_reconstruct


def options_from_settings(settings) -> ReconstructOptions:
    options = options_from_properties(ReconstructOptions, settings, PANEL_OPTIONS)
    return dataclasses.replace(options, filter=options_from_properties(FilterOptions, settings, FILTER_OPTIONS,
                                                                       FILTER_OPTIONS))


def photos_for_import(result) -> str:
    """The photo folder to give the importer for this workspace: empty when the
    importer finds the photos of the model it chooses by itself (dense/images beside
    the undistorted dense/sparse), else the original photos, which are the sparse
    model's (the originals with an undistorted model would not match its cameras)."""
    try:
        found = locate(result["workspace"])
    except WorkspaceError:
        return ""  # the importer says what is wrong
    # Without photos beside it, the model found is the sparse one this run wrote.
    return "" if found.images_dir is not None else result["images_path"]


def _importer_available() -> bool:
    return hasattr(bpy.ops.uw, "import_colmap")


class UW_OT_reconstruct(JobOperator, bpy.types.Operator):
    """Reconstruct the photos into a COLMAP workspace (features, matching, mapping, reprojection filter)"""

    bl_idname = "uw.reconstruct"
    bl_label = "Reconstruct"
    bl_options = {"REGISTER", "UNDO"}  # Import When Done adds the model to the scene
    no_redo_reason = "COLMAP runs for minutes and rewrites the workspace on disk"

    def execute(self, context):
        settings = fill_from_settings(self, context.scene.uw.reconstruct)
        if not settings.workspace_dir:
            settings.workspace_dir = default_output(context, "workspace")
        images = bpy.path.abspath(settings.images_dir)
        workspace = bpy.path.abspath(settings.workspace_dir)
        if not settings.images_dir or not settings.workspace_dir:
            self.report({"ERROR"}, "Reconstruct: choose a photo folder and a workspace folder")
            return {"CANCELLED"}
        argv = to_argv(images, workspace, options_from_settings(settings))
        if settings.dense and settings.undistort:
            argv += dense_argv(settings.dense_quality)
        return self.start_job(context, child_process_work(argv, log_path(context, workspace, "reconstruct")),
                              "Reconstruct")

    def finish(self, context, result):
        settings = self
        summary = (f"{result['registered']}/{result['images']} photos registered, "
                   f"{result['points']} points, RMS {result['rms_before']:.2f} -> "
                   f"{result['rms_after']:.2f} px")
        dense = result.get("dense")
        if dense:
            summary += f"; {dense['depth_maps']} depth maps, {dense['fused_points']:,} dense points"
        context.scene.uw.reconstruct.last_summary = summary
        for warning in result.get("warnings", []):
            self.report({"WARNING"}, f"Reconstruct: {warning}")
        self.report({"INFO"}, f"Reconstruct: {summary}; model in {result['model_path']}")
        if settings.import_after and _importer_available():
            try:
                bpy.ops.uw.import_colmap(directory=result["workspace"],
                                          images_dir=photos_for_import(result))
            except (TypeError, RuntimeError) as error:  # the importer reports its own errors
                self.report({"WARNING"}, f"Reconstruct: the import did not run: {error}")
        return {"FINISHED"}


with_arguments(UW_OT_reconstruct, UW_PG_reconstruct,
               [name for name in UW_PG_reconstruct.__annotations__ if name != "last_summary"])
classes = (UW_PG_reconstruct, UW_OT_reconstruct)


def draw(layout, context):
    settings = context.scene.uw.reconstruct
    layout.prop(settings, "images_dir")
    layout.prop(settings, "workspace_dir")
    col = layout.column(align=True)
    col.prop(settings, "camera_model")
    col.prop(settings, "matcher")
    if settings.matcher == "sequential":
        col.prop(settings, "sequential_overlap")
        col.prop(settings, "loop_detection")
    layout.prop(settings, "undistort")
    row = layout.row(align=True)
    row.enabled = settings.undistort
    row.prop(settings, "dense")
    sub = row.row()
    sub.enabled = settings.dense
    sub.prop(settings, "dense_quality", text="")
    if _importer_available():
        layout.prop(settings, "import_after")
    layout.operator(UW_OT_reconstruct.bl_idname, icon="CAMERA_DATA")
    if settings.last_summary:
        layout.label(text=settings.last_summary)


def draw_advanced(layout, context):
    settings = context.scene.uw.reconstruct
    col = layout.column(align=True)
    col.prop(settings, "camera_sharing")
    col.prop(settings, "vocabtree_images")  # auto's matcher on large surveys too
    col.prop(settings, "mapper")
    col = layout.column(align=True)
    col.label(text="Detail")
    col.prop(settings, "max_image_size")
    col.prop(settings, "max_num_features")
    col.prop(settings, "guided_matching")
    col = layout.column(align=True)
    col.label(text="Reprojection Filter")
    col.prop(settings, "max_reproj_error")
    col.prop(settings, "filter_rounds")
    col.prop(settings, "filter_min_fraction")
    col.prop(settings, "min_observations")
