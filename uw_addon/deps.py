"""Import the native libraries in the one order that works.

Importing pycolmap before cv2 makes ``cv2.imwrite`` of a PNG abort with a double
free (pycolmap's library exports its own libpng/zlib symbols). Every module that
needs pycolmap gets it from :func:`pycolmap`, which imports cv2 first and sets
COLMAP's log level (:mod:`.log`).
"""

from __future__ import annotations


def cv2():
    import cv2 as _cv2
    return _cv2


def pycolmap():
    import cv2  # noqa: F401  (must be loaded before pycolmap, see module docstring)
    import pycolmap as _pycolmap

    from .log import apply_colmap_level
    apply_colmap_level(_pycolmap)  # COLMAP's glog at the project's one level (see log.py)
    return _pycolmap
