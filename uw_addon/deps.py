"""Import the native libraries in the one order that works.

Importing pycolmap before cv2 makes ``cv2.imwrite`` of a PNG abort with a double
free (pycolmap's library exports its own libpng/zlib symbols). Every module that
needs pycolmap gets it from :func:`pycolmap`, which imports cv2 first, sets
COLMAP's log level (:mod:`.log`) and takes SIGTERM back from glog
(:func:`_take_back_sigterm`).
"""

from __future__ import annotations

import signal
import sys

from .log import apply_colmap_level


def cv2():
    import cv2 as _cv2  # lazy: heavy, loaded on first use, not by importing the core
    return _cv2


def pycolmap():
    import cv2  # noqa: F401  # lazy: cv2 must be loaded before pycolmap (see the module docstring)
    first = "pycolmap" not in sys.modules
    import pycolmap as _pycolmap  # lazy: heavy, not needed by --help

    if first:
        _take_back_sigterm()
    apply_colmap_level(_pycolmap)  # COLMAP's glog at the project's one level (see log.py)
    return _pycolmap


def _take_back_sigterm():
    """Importing pycolmap installs glog's failure signal handler, SIGTERM included: a
    SIGTERM (how the panel cancels a stage's child process) then printed a stack trace and
    killed the process at once, before it could remove its temporary files. Give SIGTERM
    back to what Python had (the CLI's cancel, or the default); glog keeps the crashes."""
    previous = signal.getsignal(signal.SIGTERM)
    if previous is None:  # a handler not set from Python (the host application's): leave it
        return
    try:
        signal.signal(signal.SIGTERM, previous)
    except ValueError:  # not the main thread: signals are not ours to set here
        pass
