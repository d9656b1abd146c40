"""The "Underwater" tab in the 3D View sidebar: a parent panel, one collapsible child panel
per stage in pipeline order, and under a stage with more options a closed "Advanced" one.

A stage module's ``draw(layout, context)`` draws its main options and buttons; its
optional ``draw_advanced(layout, context)`` the rest. The panel classes are made here,
one per stage module, so a new stage only needs its module.
"""

import bpy

from .preferences import draw_output_buttons


class UW_PT_main(bpy.types.Panel):
    bl_label = "Underwater"
    bl_idname = "UW_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Underwater"

    def draw(self, context):
        self.layout.operator("uw.check_dependencies", icon="INFO")


def _stage_name(module) -> str:
    return module.__name__.rsplit(".", 1)[-1]


def stage_panel(number, module):
    """The child panel of one stage module."""
    def draw(self, context):
        module.draw(self.layout, context)
        output = getattr(module, "OUTPUT_SETTING", None)
        if output:
            folder = getattr(getattr(context.scene.uw, _stage_name(module)), output)
            draw_output_buttons(self.layout, folder, _stage_name(module))

    def draw_header(self, context):
        self.layout.label(icon=getattr(module, "ICON", "NONE"))

    return type(f"UW_PT_{_stage_name(module)}", (bpy.types.Panel,), {
        "bl_label": f"{number}. {module.LABEL}", "bl_idname": f"UW_PT_{_stage_name(module)}",
        "bl_space_type": "VIEW_3D", "bl_region_type": "UI", "bl_category": "Underwater",
        "bl_parent_id": UW_PT_main.bl_idname, "bl_order": number,
        "draw": draw, "draw_header": draw_header})


def advanced_panel(parent, module):
    """The closed "Advanced" sub-panel of a stage: its ``draw_advanced``."""
    def draw(self, context):
        module.draw_advanced(self.layout, context)

    return type(f"{parent.bl_idname}_advanced", (bpy.types.Panel,), {
        "bl_label": "Advanced", "bl_idname": f"{parent.bl_idname}_advanced",
        "bl_space_type": "VIEW_3D", "bl_region_type": "UI", "bl_category": "Underwater",
        "bl_parent_id": parent.bl_idname, "bl_options": {"DEFAULT_CLOSED"}, "draw": draw})


def panel_classes(stage_modules):
    """The parent panel, then each stage's panel followed by its Advanced one (parents first,
    as Blender needs them registered)."""
    classes = [UW_PT_main]
    for number, module in enumerate(stage_modules, start=1):
        stage = stage_panel(number, module)
        classes.append(stage)
        if hasattr(module, "draw_advanced"):
            classes.append(advanced_panel(stage, module))
    return tuple(classes)


_registered = ()


def register(stage_modules):
    global _registered
    _registered = panel_classes(stage_modules)
    for cls in _registered:
        bpy.utils.register_class(cls)


def unregister():
    global _registered
    for cls in reversed(_registered):
        bpy.utils.unregister_class(cls)
    _registered = ()
