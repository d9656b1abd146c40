"""The layout's rules, read off the source: bpy only in ``uw_addon/blender/`` (and the Blender
layer outside the core), relative imports inside the core, one package per stage."""

import ast
from pathlib import Path

from tests.helpers import ROOT

CORE = ROOT / "uw_addon"
BLENDER_MODULES = {"bpy", "bpy_extras", "mathutils", "bmesh", "gpu", "addon_utils"}


def imported_modules(path: Path):
    """(line, module name, level) of every import statement in the file, at any depth."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, 0
        elif isinstance(node, ast.ImportFrom):
            yield node.lineno, node.module or "", node.level


def test_bpy_is_imported_only_under_blender():
    offenders = []
    for path in sorted(CORE.rglob("*.py")):
        if path.relative_to(CORE).parts[0] == "blender":
            continue
        for line, module, level in imported_modules(path):
            if level == 0 and module.split(".")[0] in BLENDER_MODULES:
                offenders.append(f"{path.relative_to(ROOT)}:{line}: import {module}")
    assert offenders == []


def test_the_walk_sees_the_blender_package_imports():
    """The control: the walk above does find bpy where it is used."""
    found = {path.name for path in (CORE / "blender").rglob("*.py")
             for _, module, level in imported_modules(path) if level == 0 and module == "bpy"}
    assert {"session.py", "mesh.py", "import_scene.py", "trim.py", "textures.py", "scene.py"} <= found


def test_core_modules_import_each_other_relatively():
    """A core that names itself ``uw_addon`` breaks when Blender loads it as
    ``bl_ext.<repo>.uw_photogrammetry.uw_addon``; only the script entry point may."""
    offenders = [f"{path.relative_to(ROOT)}:{line}: {module}"
                 for path in sorted(CORE.rglob("*.py")) if path.name != "__main__.py"
                 for line, module, level in imported_modules(path)
                 if level == 0 and module.split(".")[0] == "uw_addon"]
    assert offenders == []


def test_one_package_per_stage_in_pipeline_order():
    for package in ("io", "geometry", "enhance", "reconstruct", "dense", "surface", "import_model", "trim",
                    "recolour", "blender", "commands"):
        assert (CORE / package / "__init__.py").is_file(), package
    flat = sorted(p.name for p in CORE.glob("*.py"))
    assert flat == ["__init__.py", "__main__.py", "cli.py", "color.py", "config.py", "deps.py", "log.py",
                    "pipeline.py", "progress.py", "report.py", "resume.py"]
