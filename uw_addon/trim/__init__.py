"""The trim stage: find the cocoon of extrapolated faces around a Poisson mesh.

``cocoon`` labels each face from the points, the cameras, the mesh's own density and
its pieces; the Blender side (preview, delete) is :mod:`uw_addon.blender.trim`.
"""

from .cocoon import TrimOptions, TrimResult, camera_support, classify, largest_piece, long_faces

__all__ = ["TrimOptions", "TrimResult", "camera_support", "classify", "largest_piece", "long_faces"]
