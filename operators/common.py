"""Operators shared by every stage."""

import bpy

from ..uw_addon import dependency_report


class UW_OT_check_dependencies(bpy.types.Operator):
    """Report the versions of the bundled libraries (OpenCV, pycolmap, xatlas, SciPy)"""

    bl_idname = "uw.check_dependencies"
    bl_label = "Check Libraries"

    def execute(self, context):
        report = dependency_report()
        missing = [name for name, version in report.items() if version is None]
        text = ", ".join(f"{name} {version or 'MISSING'}" for name, version in report.items())
        self.report({"ERROR"} if missing else {"INFO"}, text)
        return {"CANCELLED"} if missing else {"FINISHED"}


classes = (UW_OT_check_dependencies,)
