"""The import stage: any COLMAP model or workspace, read into a plan of Blender data.

``plan`` finds the model (through :mod:`uw_addon.io.workspace`), its photos and meshes and
computes exact cameras, with no Blender; :mod:`uw_addon.blender.import_scene` builds the plan
in a scene.
"""

from .plan import (MESH_FILES, CameraPlan, ImportOptions, ImportPlan, MeshPlan, ModelImportError,
                   continuous_quaternions, load)

__all__ = ["MESH_FILES", "CameraPlan", "ImportOptions", "ImportPlan", "MeshPlan", "ModelImportError",
           "continuous_quaternions", "load"]
