"""Import COLMAP: the panel box, ``uw.import_colmap`` (a folder) and File > Import >
COLMAP Model, ``uw.import_colmap_file`` (a file of the model; its options in the file
browser's side panel).

The model is read in the worker thread (:func:`import_model.load`, no Blender
data); the scene is built in ``finish`` on the main thread. A call from a script
or another operator (``bpy.ops.uw.import_colmap(directory=...)``) runs
synchronously; the folder browser runs as a modal job (status bar, Esc cancels).
Adjust Last Operation (F9) re-runs an import in the foreground with the changed options
(its redo panel is ``draw``, the file browser's side panel).
"""

from pathlib import Path

import bpy
from bpy_extras.io_utils import ImportHelper

from ..uw_addon import import_model
from ..uw_addon.import_model.plan import ImportOptions
from ..uw_addon.options import panel_options
from ..uw_addon.blender import import_scene
from ..uw_addon.progress import Cancelled, Progress
from .arguments import fill_from_settings, option_properties, with_arguments
from .jobs import JobOperator, report_error

LABEL = "Import COLMAP"
ICON = "IMPORT"


IMAGES_HELP = "The photos' folder (empty: found beside the model)"
POINT_SIZE_HELP = "Half the side of each point's little cube (0: a thousandth of the model's size)"
PLANE_DEPTH_HELP = "Distance of the image planes in front of their cameras (0: a tenth of the model's size)"
UNDISTORT_HELP = ("Undistort a distorted model and its photos with pycolmap first and import the "
                  "pinhole result (else the pinhole part of the cameras is imported, with a warning)")
UNDISTORT_DIR_HELP = ("Folder for the undistorted photos and model (empty: beside the model, "
                      "'<folder>_undistorted')")


class UW_PG_import_settings(bpy.types.PropertyGroup):
    directory: bpy.props.StringProperty(
        name="Model", subtype="DIR_PATH",
        description="A COLMAP model folder or a workspace (sparse/0, dense/0/sparse, meshes)")
    images_dir: bpy.props.StringProperty(
        name="Photos", subtype="DIR_PATH",
        description=IMAGES_HELP)
    point_size: bpy.props.FloatProperty(name="Point Size", default=0.0, min=0.0, unit="LENGTH",
                                        description=POINT_SIZE_HELP)
    image_plane_depth: bpy.props.FloatProperty(name="Plane Depth", default=0.0, min=0.0, unit="LENGTH",
                                               description=PLANE_DEPTH_HELP)
    undistort: bpy.props.BoolProperty(name="Undistort", default=False, description=UNDISTORT_HELP)
    undistort_dir: bpy.props.StringProperty(name="Undistort Into", subtype="DIR_PATH",
                                            description=UNDISTORT_DIR_HELP)


UW_PG_import_settings.__annotations__.update(option_properties(ImportOptions, panel_options(ImportOptions)))
Settings = UW_PG_import_settings
# The panel's settings an import operator starts from.
SHARED_SETTINGS = ("images_dir", "import_photos", "import_meshes", "point_size", "image_planes",
                   "image_plane_depth", "animate", "undistort", "undistort_dir")


class _ImportOptions:
    """The import options as operator properties, and the import itself: shared by the
    sidebar's ``uw.import_colmap`` (a folder) and File > Import's ``uw.import_colmap_file``
    (a file of the model). Subclasses give ``model_path()``."""

    bl_options = {"REGISTER", "UNDO"}

    # The panel's settings (SHARED_SETTINGS) are added to each subclass by with_arguments.
    __annotations__ = option_properties(ImportOptions, ("import_cameras", "import_points"))
    # Set by invoke (the file browser): run as a modal job instead of blocking.
    as_job: bpy.props.BoolProperty(default=False, options={"HIDDEN", "SKIP_SAVE"},
                                   description="Run in the background with progress (set by the file browser)")

    def options_from_settings(self, context):
        settings = context.scene.uw.import_model
        for name in SHARED_SETTINGS:
            setattr(self, name, getattr(settings, name))

    def import_options(self, path):
        undistort_dir = None
        if self.undistort:
            folder = Path(path).resolve()
            undistort_dir = bpy.path.abspath(self.undistort_dir) or str(folder.parent / f"{folder.name}_undistorted")
        return import_model.ImportOptions(
            path=path, images_dir=bpy.path.abspath(self.images_dir) or None,
            import_cameras=self.import_cameras, import_photos=self.import_photos,
            image_planes=self.image_planes, image_plane_depth=self.image_plane_depth or None,
            import_points=self.import_points, import_meshes=self.import_meshes, animate=self.animate,
            undistort_dir=undistort_dir, point_radius=self.point_size or None)

    def execute(self, context):
        fill_from_settings(self, context.scene.uw.import_model)  # what a script did not give
        path = self.model_path()
        if not path:
            self.report({"ERROR"}, "Import COLMAP: choose a model or workspace folder")
            return {"CANCELLED"}
        self._options = self.import_options(path)

        def work(progress):
            try:
                return import_model.load(self._options, progress)
            except import_model.ModelImportError as error:
                raise RuntimeError(str(error)) from None

        if self.as_job:
            context.scene.uw.import_model.directory = path
            return self.start_job(context, work, "Import COLMAP")
        try:  # scripts and other operators: synchronous, errors reported (Blender keeps running)
            plan = work(Progress())
        except (RuntimeError, Cancelled) as error:
            self.report({"ERROR"}, f"Import COLMAP: {error}")
            return {"CANCELLED"}
        return self.finish(context, plan)

    def finish(self, context, plan):
        try:
            result = import_scene.build(plan, self._options, context.scene)
        except Exception as error:  # nothing is left behind: build removes what it made
            report_error(self, "Import COLMAP", error)
            return {"CANCELLED"}
        for warning in result["warnings"]:
            self.report({"WARNING"}, warning)
        self.report({"INFO"}, f"Imported {result['cameras']} cameras, {result['points']} points and "
                              f"{len(result['meshes'])} mesh(es) into '{result['collection']}'")
        return {"FINISHED"}

    def draw(self, context):
        """The file browser's side panel, in sections as Blender's own importers have them."""
        layout = self.layout
        layout.use_property_split = True
        header, body = layout.panel("UW_import_include", default_closed=False)
        header.label(text="Include")
        if body:
            body.prop(self, "import_cameras")
            column = body.column()
            column.enabled = self.import_cameras
            column.prop(self, "import_photos")
            column.prop(self, "image_planes")
            sub = column.column()
            sub.enabled = self.image_planes
            sub.prop(self, "image_plane_depth")
            column.prop(self, "animate")
            body.prop(self, "import_points")
            sub = body.column()
            sub.enabled = self.import_points or self.import_meshes
            sub.prop(self, "point_size")
            body.prop(self, "import_meshes")
        header, body = layout.panel("UW_import_photos", default_closed=True)
        header.label(text="Photos and Lens")
        if body:
            body.prop(self, "images_dir")
            body.prop(self, "undistort")
            sub = body.column()
            sub.enabled = self.undistort
            sub.prop(self, "undistort_dir")


class UW_OT_import_colmap(_ImportOptions, JobOperator, bpy.types.Operator):
    """Import a COLMAP model or workspace folder: cameras with photos, point cloud, meshes"""

    bl_idname = "uw.import_colmap"
    bl_label = "Import COLMAP"

    directory: bpy.props.StringProperty(
        name="Model", subtype="DIR_PATH", options={"SKIP_SAVE"},
        description="A COLMAP model folder or a workspace (sparse/0, dense/0/sparse, meshes)")
    filter_folder: bpy.props.BoolProperty(default=True, options={"HIDDEN", "SKIP_SAVE"},
                                          description="The file browser shows folders only")

    def invoke(self, context, event):
        self.options_from_settings(context)
        self.as_job = True
        if self.directory:  # the panel's button, with the folder already chosen
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def model_path(self):
        return bpy.path.abspath(self.directory) if self.directory else ""


class UW_OT_import_colmap_file(_ImportOptions, ImportHelper, JobOperator, bpy.types.Operator):
    """Import a COLMAP model (.bin or .txt: pick any file of the model folder, or the folder of
    a workspace): cameras with photos, points, meshes"""

    bl_idname = "uw.import_colmap_file"
    bl_label = "Import COLMAP Model"

    filename_ext = ".bin"
    filter_glob: bpy.props.StringProperty(default="*.bin;*.txt", options={"HIDDEN"},
                                          description="The files the browser shows")

    def invoke(self, context, event):
        self.options_from_settings(context)
        self.as_job = True
        return ImportHelper.invoke(self, context, event)

    def model_path(self):
        """The chosen file's folder (cameras.bin, images.txt...), or the chosen folder."""
        if not self.filepath:
            return ""
        path = Path(bpy.path.abspath(self.filepath))
        return str(path if path.is_dir() else path.parent)


def menu_import(self, context):
    self.layout.operator(UW_OT_import_colmap_file.bl_idname, text="COLMAP Model (.bin/.txt)")


class UW_OT_use_colmap_camera(bpy.types.Operator):
    """Look through the active imported camera, with its render size and pixel aspect"""

    bl_idname = "uw.use_colmap_camera"
    bl_label = "Look Through Camera"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.type == "CAMERA" and "colmap_width" in obj

    def execute(self, context):
        import_scene.use_camera(context.active_object, context.scene)
        return {"FINISHED"}


for _operator in (UW_OT_import_colmap, UW_OT_import_colmap_file):
    with_arguments(_operator, UW_PG_import_settings, SHARED_SETTINGS)
classes = (UW_PG_import_settings, UW_OT_import_colmap, UW_OT_import_colmap_file, UW_OT_use_colmap_camera)
MENUS = (("TOPBAR_MT_file_import", menu_import),)


def draw(layout, context):
    settings = context.scene.uw.import_model
    layout.prop(settings, "directory")
    layout.prop(settings, "images_dir")
    row = layout.row()
    row.prop(settings, "import_photos")
    row.prop(settings, "import_meshes")
    layout.prop(settings, "point_size")
    op = layout.operator(UW_OT_import_colmap.bl_idname, icon="IMPORT")
    op.directory = settings.directory
    layout.operator(UW_OT_use_colmap_camera.bl_idname, icon="VIEW_CAMERA")


def draw_advanced(layout, context):
    settings = context.scene.uw.import_model
    row = layout.row(align=True)
    row.prop(settings, "image_planes")
    sub = row.row()
    sub.enabled = settings.image_planes
    sub.prop(settings, "image_plane_depth", text="")
    layout.prop(settings, "animate")
    row = layout.row(align=True)
    row.prop(settings, "undistort", toggle=True)
    sub = row.row()
    sub.enabled = settings.undistort
    sub.prop(settings, "undistort_dir", text="")
