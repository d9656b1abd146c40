"""The surface stage: a mesh from the reconstructed points, then its texture atlas.

``meshing`` makes the Poisson mesh (extrapolated: it closes holes, the cocoon that
trimming removes), ``texture`` unwraps it and paints its pages from the photos,
``build`` runs both on a workspace.
"""

from .build import SurfaceError, SurfaceOptions, run_surface
from .meshing import MeshOptions
from .texture import TextureOptions

__all__ = ["MeshOptions", "SurfaceError", "SurfaceOptions", "TextureOptions", "run_surface"]
