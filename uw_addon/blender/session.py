"""Opening and saving .blend files for the CLI stages that need Blender data.

Works in both headless forms: ``python -m uw_addon`` with the ``bpy`` module, and
inside a Blender binary (``blender -b scene.blend --python .../__main__.py --``),
where the scene is already loaded and ``--blend`` may be left out.
``bpy`` is imported inside the functions: the core stays importable without it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import tempfile
from pathlib import Path

from ..io.files import atomic_path
from ..log import ROOT_LOGGER


class BlendFileError(Exception):
    pass


# What our steps create: the importer (cameras, photos, points with their node group and
# material, meshes, camera path) and Blender's OBJ importer (meshes, materials, images).
DATA_KINDS = ("collections", "objects", "meshes", "cameras", "images", "materials", "node_groups", "actions")


@contextlib.contextmanager
def removed_on_error():
    """Every datablock made inside the block is removed again if the block raises (a
    cancel included): a failed step leaves the file as it was."""
    import bpy  # lazy: the core imports without Blender
    before = {kind: set(getattr(bpy.data, kind)) for kind in DATA_KINDS}
    try:
        yield
    except BaseException:
        bpy.data.batch_remove([block for kind in DATA_KINDS for block in getattr(bpy.data, kind)
                               if block not in before[kind]])
        raise


@contextlib.contextmanager
def _descriptor_redirected(descriptor: int, stream, target_fileno: int):
    """File ``descriptor`` (1 or 2, whose Python ``stream`` is flushed around the block) points
    at ``target_fileno`` for the block: Blender's C code and add-ons write there directly."""
    stream.flush()
    saved = os.dup(descriptor)
    try:
        os.dup2(target_fileno, descriptor)
        yield
    finally:
        stream.flush()
        os.dup2(saved, descriptor)
        os.close(saved)


@contextlib.contextmanager
def native_stderr_logged():
    """What Blender's C code writes on file descriptor 2 during the block goes to the log at
    debug level instead of the terminal: a headless Workbench render here prints three
    "EGL Error (0x3009): EGL_BAD_MATCH" lines while its GPU context falls back, and renders
    all the same (bpy 5.0.1, measured); a user reading them would think it failed."""
    with tempfile.TemporaryFile() as caught:
        try:
            with _descriptor_redirected(2, sys.stderr, caught.fileno()):
                yield
        finally:
            caught.seek(0)
            text = caught.read().decode("utf-8", "replace").strip()
            if text:
                logging.getLogger(ROOT_LOGGER).debug(f"Blender on stderr: {text}")


@contextlib.contextmanager
def blender_output_quieted():
    """Blender's own prints on stdout (the OBJ importer's timing, "Info: Saved copy as",
    the glTF exporter's INFO lines) go nowhere for the block, unless the log is verbose."""
    if logging.getLogger(ROOT_LOGGER).isEnabledFor(logging.DEBUG):
        yield
        return
    with open(os.devnull, "wb") as devnull, _descriptor_redirected(1, sys.stdout, devnull.fileno()):
        yield


def require_bpy():
    """``bpy``, or a :class:`BlendFileError` saying it is not available here."""
    try:
        import bpy  # lazy: the core imports without Blender
    except ImportError as error:
        raise BlendFileError(f"Blender's bpy module is not available here ({error})") from error
    return bpy


def open_file_path() -> str:
    """The path of the .blend open in this Blender ('' for an unsaved file)."""
    return require_bpy().data.filepath


def open_blend(path=None):
    """Load ``path`` (or keep the loaded file when None); return ``bpy``."""
    import bpy  # lazy: the core imports without Blender
    if path is None:
        if not bpy.data.filepath and not bpy.app.background:
            raise BlendFileError("no .blend given (--blend FILE) and none is open")
        return bpy
    path = Path(path)
    if not path.is_file():
        raise BlendFileError(f"{path}: no such .blend file")
    try:
        bpy.ops.wm.open_mainfile(filepath=str(path.resolve()))
    except RuntimeError as error:
        raise BlendFileError(f"{path}: Blender could not open it ({error})") from error
    return bpy


def new_blend():
    """An empty scene (factory settings, no default cube); return ``bpy``."""
    import bpy  # lazy: the core imports without Blender
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy


def save_blend(path) -> Path:
    """Save the current data to ``path`` atomically (a copy: the open file keeps its name)."""
    import bpy  # lazy: the core imports without Blender
    path = Path(path).resolve()
    with contextlib.ExitStack() as cleanup:
        tmp = cleanup.enter_context(atomic_path(path))
        # Blender keeps the file it saves over (the empty temporary one) as "<file>1":
        # removed whether the save succeeds or not.
        cleanup.callback(lambda: Path(str(tmp) + "1").unlink(missing_ok=True))
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp), copy=True, check_existing=False)
    return path
