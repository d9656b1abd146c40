HELP = "Import a COLMAP model or workspace into a .blend: cameras, point cloud, meshes"
NOT_BUILT = "tracked in issue #4"
