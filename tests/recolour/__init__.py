"""uw_addon.recolour and its Blender side."""
