"""One log for the project's messages, and COLMAP's at one level for every stage.

The project logs through the standard :mod:`logging` module under the ``uw_addon``
logger (``get_logger(__name__)`` in a module). The CLI calls :func:`configure` once:
warnings and errors go to stderr as ``uw_addon <stage>: warning: ...``; ``--verbose``
adds the info and debug messages, ``--quiet`` keeps errors only. Progress is not
logged: it has its own line format (:mod:`.progress`), which a parent process parses.

COLMAP logs through glog from C++, straight to stderr: without a level set, every
pycolmap call (undistortion, fusion, Poisson) prints its INFO lines, about half of the
stderr lines of a pipeline run. :func:`set_colmap_level` sets glog's threshold; the CLI
applies the same level for every stage, as pycolmap is loaded (:mod:`.deps`).
"""

from __future__ import annotations

import logging
import sys

ROOT_LOGGER = "uw_addon"

QUIET, NORMAL, VERBOSE = -1, 0, 1

# glog's levels: 0 INFO, 1 WARNING, 2 ERROR, 3 FATAL.
_COLMAP_LEVEL = {QUIET: 2, NORMAL: 1, VERBOSE: 0}
_PYTHON_LEVEL = {QUIET: logging.ERROR, NORMAL: logging.INFO, VERBOSE: logging.DEBUG}


def get_logger(name: str) -> logging.Logger:
    """The project's logger for a module (``get_logger(__name__)``)."""
    if not name.startswith(ROOT_LOGGER):
        name = f"{ROOT_LOGGER}.{name}"
    # Blender loads the core as bl_ext.<repo>.uw_photogrammetry.uw_addon: one root all the same.
    return logging.getLogger(ROOT_LOGGER + name[name.index(ROOT_LOGGER) + len(ROOT_LOGGER):])


class _StageFormatter(logging.Formatter):
    def __init__(self, stage: str):
        super().__init__()
        self.stage = stage

    def format(self, record: logging.LogRecord) -> str:
        level = record.levelname.lower()
        prefix = f"uw_addon {self.stage}: " if self.stage else "uw_addon: "
        text = record.getMessage()
        if level in ("warning", "error", "critical"):
            text = f"{level}: {text}"
        if record.exc_info and logging.getLogger(ROOT_LOGGER).isEnabledFor(logging.DEBUG):
            text += "\n" + self.formatException(record.exc_info)
        return prefix + text


def configure(verbosity: int = NORMAL, stage: str = "", stream=None) -> None:
    """Route the project's log to ``stream`` (stderr) at ``verbosity``; set COLMAP's level to match."""
    logger = logging.getLogger(ROOT_LOGGER)
    for handler in [h for h in logger.handlers if getattr(h, "_uw_cli", False)]:
        logger.removeHandler(handler)
    handler = logging.StreamHandler(stream if stream is not None else sys.stderr)
    handler._uw_cli = True
    handler.setFormatter(_StageFormatter(stage))
    logger.addHandler(handler)
    logger.setLevel(_PYTHON_LEVEL[verbosity])
    logger.propagate = False
    set_colmap_level(verbosity)


_verbosity = NORMAL


def set_colmap_level(verbosity: int = NORMAL) -> None:
    """glog's threshold for every later pycolmap call in this process (warnings by default).

    Applied when :func:`uw_addon.deps.pycolmap` loads pycolmap, and at once if it is loaded."""
    global _verbosity
    _verbosity = verbosity
    if "pycolmap" in sys.modules:
        apply_colmap_level(sys.modules["pycolmap"])


def verbosity() -> int:
    """The level last set for COLMAP (QUIET, NORMAL or VERBOSE): a child process gets it too."""
    return _verbosity


def apply_colmap_level(pycolmap) -> None:
    pycolmap.logging.minloglevel = _COLMAP_LEVEL[_verbosity]

