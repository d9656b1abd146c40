"""uw_addon.reconstruct: SfM with pycolmap, the reprojection filter."""
