"""uw_addon.surface: meshing and texturing."""
