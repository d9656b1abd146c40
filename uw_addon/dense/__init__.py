"""The dense stage: depth and normal maps per photo, fused into a dense point cloud."""
