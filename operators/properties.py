"""``scene.uw``: one settings group, with one pointer per stage's ``Settings``."""

import bpy

_settings_class = None


def register(stage_modules):
    global _settings_class
    annotations = {}
    for module in stage_modules:
        if module.Settings is not None:
            annotations[module.__name__.rsplit(".", 1)[-1]] = bpy.props.PointerProperty(
                type=module.Settings, description=f"Settings of the {module.LABEL} stage")
    _settings_class = type("UW_PG_settings", (bpy.types.PropertyGroup,),
                           {"__annotations__": annotations})
    bpy.utils.register_class(_settings_class)
    bpy.types.Scene.uw = bpy.props.PointerProperty(
        type=_settings_class, description="Underwater Photogrammetry settings, one group per stage")


def unregister():
    global _settings_class
    del bpy.types.Scene.uw
    bpy.utils.unregister_class(_settings_class)
    _settings_class = None
