"""The Blender layer: operators, the sidebar panel and the scene settings.

Each stage has one module here (pipeline order below). A stage module provides
``LABEL`` (its box heading), ``Settings`` (a PropertyGroup or None), ``classes``
(registered in order), ``draw(layout, context)`` for its main options in its panel and,
optionally, ``draw_advanced(layout, context)`` for the rest (a closed sub-panel).
Bulk data goes in and out of Blender through ``foreach_get``/``foreach_set``;
the work itself is done by ``uw_addon`` (the core). ``command`` registers the command line
as ``blender --command uw_photogrammetry <stage> ...``.
"""

import bpy

from . import (command, common, enhance, import_model, panel, pipeline, preferences, properties, recolour,
               reconstruct, trim)

STAGE_MODULES = (enhance, reconstruct, import_model, trim, recolour, pipeline)
SHARED_MODULES = (common, preferences)
EXTRA_CLASSES = preferences.classes


def register():
    for module in SHARED_MODULES + STAGE_MODULES:
        for cls in module.classes:
            _one_line_description(cls)
            bpy.utils.register_class(cls)
    properties.register(STAGE_MODULES)
    panel.register(STAGE_MODULES)
    for menu, draw in _menus():
        getattr(bpy.types, menu).append(draw)
    command.register()


def unregister():
    command.unregister()
    for menu, draw in _menus():
        getattr(bpy.types, menu).remove(draw)
    panel.unregister()
    properties.unregister()
    for module in reversed(SHARED_MODULES + STAGE_MODULES):
        for cls in reversed(module.classes):
            bpy.utils.unregister_class(cls)


def _one_line_description(cls):
    """Blender takes an operator's tooltip from its docstring as written: a docstring wrapped
    over lines would show its newlines and indentation. Its words on one line instead."""
    if "bl_description" not in cls.__dict__ and cls.__doc__:
        cls.bl_description = " ".join(cls.__doc__.split())


def _menus():
    """(menu class name, draw function) pairs the stage modules add to Blender's menus."""
    return [pair for module in STAGE_MODULES for pair in getattr(module, "MENUS", ())]
