"""The extension's preferences (Edit > Preferences > Add-ons) and the "open folder" buttons.

Preferences exist only when Blender enabled the extension (its add-on entry); a
registration by hand (tests, a script) has none, and :func:`preferences` then gives
the defaults.
"""

import os
from pathlib import Path
from types import SimpleNamespace

import bpy

from ..uw_addon.enhance.batch import default_jobs

ROOT_PACKAGE = __package__.rsplit(".", 1)[0]  # the extension's module: bl_ext.<repo>.uw_photogrammetry


class UW_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ROOT_PACKAGE

    output_dir: bpy.props.StringProperty(
        name="Default Output Folder", subtype="DIR_PATH",
        description="Where a stage writes when its own output folder is empty: <folder>/enhanced for "
                    "Enhance, <folder>/workspace for Reconstruct")
    workers: bpy.props.IntProperty(
        name="Workers", default=default_jobs(), min=1, max=64,
        description="Photos enhanced at once when Enhance's Workers is 0 (1-64, one process each)")
    keep_colmap_log: bpy.props.BoolProperty(
        name="Keep COLMAP's Log", default=False,
        description="Write each run's whole log, COLMAP's own lines included, as <stage>.log in its "
                    "output folder (else only the last lines of an error are kept)")

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "output_dir")
        layout.prop(self, "workers")
        layout.prop(self, "keep_colmap_log")
        layout.operator("uw.check_dependencies", icon="INFO")


_DEFAULTS = SimpleNamespace(output_dir="", workers=default_jobs(), keep_colmap_log=False)


def preferences(context=None):
    """The extension's preferences, or their defaults when Blender did not enable it."""
    addon = (context or bpy.context).preferences.addons.get(ROOT_PACKAGE)
    return addon.preferences if addon is not None and addon.preferences is not None else _DEFAULTS


def default_output(context, name: str) -> str:
    """``<Default Output Folder>/<name>``, or "" without a default folder."""
    folder = preferences(context).output_dir
    return str(Path(bpy.path.abspath(folder)) / name) if folder else ""


def log_path(context, folder: str, stage: str):
    """Where the run's whole log goes (``<folder>/<stage>.log``), or None when not kept."""
    return Path(folder) / f"{stage}.log" if folder and preferences(context).keep_colmap_log else None


class UW_OT_open_folder(bpy.types.Operator):
    """Open a stage's output folder, or a file of it (its summary, its log), in the system's file browser"""

    bl_idname = "uw.open_folder"
    bl_label = "Open Output Folder"

    path: bpy.props.StringProperty(name="Path", subtype="FILE_PATH", options={"SKIP_SAVE"},
                                   description="The folder or file to open")

    def execute(self, context):
        path = bpy.path.abspath(self.path)
        if not path or not os.path.exists(path):
            self.report({"ERROR"}, f"Open: {path or 'no folder chosen'} does not exist (yet)")
            return {"CANCELLED"}
        return bpy.ops.wm.path_open(filepath=path)


def draw_output_buttons(layout, folder: str, stage: str):
    """The "open output folder" button of a stage's panel, and its log's once there is one."""
    row = layout.row(align=True)
    row.enabled = bool(folder)
    row.operator(UW_OT_open_folder.bl_idname, icon="FILE_FOLDER").path = folder
    here = Path(bpy.path.abspath(folder)) if folder else None
    for name, text, icon in (("summary.json", "Summary", "INFO"), (f"{stage}.log", "Log", "TEXT")):
        if here is not None and (here / name).is_file():
            row.operator(UW_OT_open_folder.bl_idname, text=text, icon=icon).path = str(here / name)


classes = (UW_AP_preferences, UW_OT_open_folder)
