"""The layout's rules, read off the source: bpy only in ``uw_addon/blender/`` (and the Blender
layer outside the core), relative imports inside the core, one package per stage, no import
cycle, an import inside a function only with its reason, and a command line that starts without
the heavy libraries."""

import ast
import json
import subprocess
import sys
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
                    "recolour", "blender", "commands", "pipeline"):
        assert (CORE / package / "__init__.py").is_file(), package
    flat = sorted(p.name for p in CORE.glob("*.py"))
    assert flat == ["__init__.py", "__main__.py", "cli.py", "color.py", "deps.py", "executor.py", "log.py",
                    "options.py", "processes.py", "progress.py"]


def _module_graph():
    """{module: modules it imports, at any depth (inside functions too)} within uw_addon."""
    modules = {}
    for path in CORE.rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        modules[".".join(parts[:-1]) if parts[-1] == "__init__" else ".".join(parts)] = path
    graph = {name: set() for name in modules}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.ImportFrom) or not node.level:
                continue
            base = package.split(".")[:len(package.split(".")) - node.level + 1]
            target = ".".join(base + ([node.module] if node.module else []))
            for candidate in [target] + [f"{target}.{alias.name}" for alias in node.names]:
                if candidate in modules and candidate != name and not name.startswith(candidate + "."):
                    graph[name].add(candidate)
    return graph


def import_cycles(graph) -> list:
    """Every cycle through each module of ``graph`` ({module: modules it imports}), as text."""
    cycles = []
    for start in graph:
        stack, seen = [(start, [start])], set()
        while stack:
            node, path = stack.pop()
            for nxt in graph[node]:
                if nxt == start:
                    cycles.append(" -> ".join(path + [start]))
                elif nxt not in seen:
                    seen.add(nxt)
                    stack.append((nxt, path + [nxt]))
    return cycles


def test_no_import_cycle_in_the_core():
    """Imports inside functions count: a cycle they hide is still one."""
    assert import_cycles(_module_graph()) == []


def test_the_cycle_check_sees_a_cycle():
    """The control: the detector finds a cycle where there is one, and the walk finds the edges of a
    known import."""
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a -> b -> c -> a",
                                                                              "b -> c -> a -> b", "c -> a -> b -> c"]
    graph = _module_graph()
    assert "uw_addon.pipeline.stages" in graph["uw_addon.pipeline.run"]
    assert "uw_addon.options" in graph["uw_addon.enhance.options"]


def function_imports(path: Path):
    """(line, source line) of every import statement inside a function of the file."""
    lines = path.read_text().splitlines()
    found = set()
    for function in ast.walk(ast.parse("\n".join(lines), str(path))):
        if isinstance(function, (ast.FunctionDef, ast.AsyncFunctionDef)):
            found |= {node.lineno for node in ast.walk(function) if isinstance(node, (ast.Import, ast.ImportFrom))}
    return [(line, lines[line - 1]) for line in sorted(found)]


def test_an_import_inside_a_function_says_why():
    """An import belongs at the top of its module unless it must wait: Blender (the core imports
    without it), the cv2-before-pycolmap order, a heavy library the command line does not load.
    Each one left inside a function says which on its line: ``# lazy: <reason>``
    (docs/decisions/lazy-imports.md)."""
    unexplained = [f"{path.relative_to(ROOT)}:{line}: {text.strip()}"
                   for folder in (CORE, ROOT / "operators") for path in sorted(folder.rglob("*.py"))
                   for line, text in function_imports(path) if "# lazy: " not in text]
    assert unexplained == []


def test_the_walk_sees_the_imports_inside_functions():
    """The control: the walk above finds bpy where the Blender package imports it, in a function."""
    lines = [text for _, text in function_imports(CORE / "blender" / "session.py")]
    assert any(text.strip().startswith("import bpy") for text in lines)


HEAVY_MODULES = ("pycolmap", "scipy", "xatlas", "bpy")


def test_the_command_line_starts_without_the_heavy_libraries():
    """Importing the CLI and printing its help load none of pycolmap, SciPy, xatlas or Blender:
    a stage pays for the libraries it uses, when it uses them (a fresh interpreter)."""
    child = f"""
import contextlib, io, json, sys
heavy = {HEAVY_MODULES!r}
import uw_addon.cli
imported = [name for name in heavy if name in sys.modules]
with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):
    uw_addon.cli.main(["--help"])
print(json.dumps({{"import": imported, "help": [name for name in heavy if name in sys.modules]}}))
"""
    result = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1]) == {"import": [], "help": []}
