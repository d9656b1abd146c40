"""Underwater Photogrammetry: a Blender extension that takes a dive survey's photos
to an exhibition-ready, photo-realistic 3D model.

The repository root is the extension. ``uw_addon/`` is the bpy-free core,
``operators/`` the Blender layer; this file only registers.
"""


def register():
    from . import operators
    operators.register()


def unregister():
    from . import operators
    operators.unregister()
