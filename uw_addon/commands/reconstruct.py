HELP = "Reconstruct photos into a COLMAP workspace (pycolmap), with the iterative reprojection filter"
NOT_BUILT = "tracked in issue #4"
