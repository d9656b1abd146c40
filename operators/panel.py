"""The "Underwater" tab in the 3D View sidebar: one box per stage, in pipeline order."""

import bpy

_stage_modules = ()


class UW_PT_main(bpy.types.Panel):
    bl_label = "Underwater Photogrammetry"
    bl_idname = "UW_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Underwater"

    def draw(self, context):
        layout = self.layout
        for number, module in enumerate(_stage_modules, start=1):
            box = layout.box()
            box.label(text=f"{number}. {module.LABEL}", icon=getattr(module, "ICON", "NONE"))
            module.draw(box, context)
        layout.operator("uw.check_dependencies", icon="INFO")


def register(stage_modules):
    global _stage_modules
    _stage_modules = tuple(stage_modules)
    bpy.utils.register_class(UW_PT_main)


def unregister():
    bpy.utils.unregister_class(UW_PT_main)
