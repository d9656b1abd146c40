"""The dense stage: CPU multi-view stereo for a COLMAP dense workspace, then fusion.

Entry point: :func:`run_dense` (``stage.py``). Modules: ``maps`` (COLMAP's .bin maps
and stereo cfgs), ``neighbours`` (sources and depth range per photo), ``stereo``
(plane sweep, geometric check, normals), ``fuse`` (COLMAP fusion), ``stage``.
Nothing here imports bpy.
"""

from .stage import DenseError, DenseOptions, DenseResult, run_dense

__all__ = ["DenseError", "DenseOptions", "DenseResult", "run_dense"]
