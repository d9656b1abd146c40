"""The reconstruct stage: photos to a standard COLMAP workspace (pycolmap, CPU).

``sfm`` extracts features, matches and maps; ``reproj_filter`` is the iterative
reprojection-error filter with bundle adjustment that follows.
"""

from .reproj_filter import FilterOptions, filter_reconstruction
from .sfm import ReconstructError, ReconstructOptions, ReconstructResult, run_reconstruct

__all__ = ["FilterOptions", "ReconstructError", "ReconstructOptions", "ReconstructResult",
           "filter_reconstruction", "run_reconstruct"]
