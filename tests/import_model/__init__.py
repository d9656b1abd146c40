"""uw_addon.import_model and its Blender side."""
