"""uw_addon.dense: depth maps, their files, fusion, the dense stage against the truth."""
