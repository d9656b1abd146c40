"""uw_addon.geometry: cameras, rasteriser, mesh measures."""
