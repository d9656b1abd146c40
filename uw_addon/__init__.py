"""Core of the underwater photogrammetry extension.

Plain Python on numpy, OpenCV, pycolmap, xatlas and scipy. Nothing here imports
``bpy`` at module level: the CLI and the tests run the core without Blender, and
the few modules that build Blender data import ``bpy`` inside their functions.
"""

from . import deps

__version__ = "0.1.0"


def dependency_report() -> dict:
    """Version of each bundled library, or None where it does not import."""
    versions = {}
    for name, load in (("opencv", deps.cv2), ("pycolmap", deps.pycolmap),
                       ("xatlas", lambda: __import__("xatlas")),
                       ("scipy", lambda: __import__("scipy")), ("numpy", lambda: __import__("numpy"))):
        try:
            module = load()
            versions[name] = getattr(module, "__version__", "unknown")
        except ImportError:
            versions[name] = None
    return versions
