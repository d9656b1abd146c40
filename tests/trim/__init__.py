"""uw_addon.trim and its Blender side."""
