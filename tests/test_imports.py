"""Importing the core: no bpy, and the native libraries in the one order that works (deps.py)."""

import subprocess
import sys
import textwrap

import pytest

from tests.helpers import ROOT


def run_python(code: str):
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, cwd=ROOT, timeout=300)


def test_core_import_leaves_bpy_out():
    result = run_python("""
        import sys, pkgutil, importlib
        import uw_addon
        for info in pkgutil.walk_packages(uw_addon.__path__, "uw_addon."):
            importlib.import_module(info.name)
        print("bpy" in sys.modules)
    """)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"


_PNG_CHECK = """
        import numpy as np, cv2
        img = (np.arange(64 * 64 * 3) % 251).astype(np.uint8).reshape(64, 64, 3)
        assert cv2.imwrite({out!r}, img)
        assert (cv2.imread({out!r}) == img).all()
        print("ok")
"""


@pytest.mark.parametrize("load_pycolmap_first", [False, True], ids=["modules only", "then pycolmap"])
def test_png_write_works_after_importing_every_module(tmp_path, load_pycolmap_first):
    """pycolmap loaded before cv2 makes cv2.imwrite(.png) abort (double free).
    Importing every module must not load pycolmap ahead of cv2; nor must the product's own
    way of loading pycolmap (deps) afterwards."""
    out = tmp_path / "after_import.png"
    result = run_python(f"""
        import pkgutil, importlib, sys
        import uw_addon
        for info in pkgutil.walk_packages(uw_addon.__path__, "uw_addon."):
            importlib.import_module(info.name)
        loaded = list(sys.modules)
        assert "pycolmap" not in loaded or ("cv2" in loaded and loaded.index("cv2") < loaded.index("pycolmap")), \
            "a module imports pycolmap before cv2"
        if {load_pycolmap_first!r}:
            from uw_addon import deps
            deps.pycolmap()
    """ + _PNG_CHECK.format(out=str(out)))
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def test_the_import_order_trap_is_real(tmp_path):
    """The control for the test above: plain pycolmap before cv2 does break the PNG write
    in the pinned versions, so the test above guards something."""
    out = tmp_path / "trap.png"
    result = run_python("import pycolmap\n" + textwrap.dedent(_PNG_CHECK.format(out=str(out))))
    assert result.returncode < 0, (result.returncode, result.stderr[-500:])  # killed by a signal (abort)
