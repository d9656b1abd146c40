"""Finding things in a COLMAP model folder or workspace: the model, its photos, its meshes.

One discovery for every stage that opens a workspace (import, surface, dense). A workspace
is what COLMAP (and ``reconstruct``) writes: ``sparse/0`` (or ``sparse``, or several
``sparse/N``), ``images/``, and the undistorted ``dense/`` (or ``dense/0``) with its own
``images/`` and ``sparse/``, where fused points and meshes also live.
"""

from __future__ import annotations

import posixpath
from dataclasses import dataclass, field
from pathlib import Path

from . import colmap
from .images import PHOTO_SUFFIXES


class WorkspaceError(Exception):
    """No model where one was looked for, or a path that is not there; the message names it."""


@dataclass
class Location:
    root: Path          # the folder the user gave, or the workspace around a model folder
    model_dir: Path
    images_dir: Path | None
    mesh_dirs: list
    notes: list = field(default_factory=list)


def locate(path, images_dir=None, prefer_undistorted=True) -> Location:
    """Find the model, the photos and the meshes in a model folder or a workspace."""
    given = Path(path).expanduser()
    if not given.exists():
        raise WorkspaceError(f"{given}: no such file or folder")
    if given.is_file():
        given = given.parent
    given = given.resolve()
    notes = []
    if colmap.looks_like_model(given):
        model_dir = given
        root = given.parent.parent if given.parent.name == "sparse" else (
            given.parent if given.name == "sparse" else given)
    else:
        sparse = [given / "sparse" / "0", given / "sparse"]
        sparse += sorted(p for p in (given / "sparse").glob("*") if p.is_dir() and p.name != "0")
        dense = [given / "dense" / "0" / "sparse", given / "dense" / "sparse"]
        dense = [d for d in dense if colmap.looks_like_model(d)]
        sparse = [s for s in sparse if colmap.looks_like_model(s)]
        if prefer_undistorted and dense and (dense[0].parent / "images").is_dir():
            candidates = dense + sparse
        else:
            candidates = sparse + dense
        if not candidates:
            raise WorkspaceError(_no_model_message(given))
        model_dir, root = candidates[0], given
        others = [str(c.relative_to(given)) for c in candidates[1:] if c.parent.name == "sparse"]
        if others:
            notes.append(f"{given}: also holds the model(s) {', '.join(others)}; imported "
                         f"{model_dir.relative_to(given)}")
    if images_dir is not None:
        photos = Path(images_dir).expanduser().resolve()
        if not photos.is_dir():
            raise WorkspaceError(f"{photos}: no such images folder")
    else:
        photos = None
        if model_dir.name == "sparse" and (model_dir.parent / "images").is_dir():
            photos = model_dir.parent / "images"  # dense/[0/]images beside dense/[0/]sparse
        else:
            for folder in (model_dir, model_dir.parent, model_dir.parent.parent, root):
                if (folder / "images").is_dir():
                    photos = folder / "images"
                    break
    mesh_dirs = list(dict.fromkeys([model_dir.parent, root / "dense" / "0", root / "dense", root]))
    return Location(root, model_dir, photos, [d for d in mesh_dirs if d.is_dir()], notes)


def _no_model_message(folder: Path) -> str:
    photos = [p for p in folder.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES] if folder.is_dir() else []
    looked = "., sparse/0, sparse, dense/0/sparse, dense/sparse"
    message = (f"{folder}: no COLMAP model found (looked for cameras, images and points3D "
               f".bin/.txt in {looked})")
    if photos:
        message += (f"; it holds {len(photos)} photo(s): reconstruct them first "
                    "(python -m uw_addon reconstruct)")
    return message


def safe_photo_path(images_dir: Path, name: str) -> Path:
    """``images_dir / name``, refusing names that leave the folder (``..``, absolute, drive).

    The name is judged as the model writes it, not where a symbolic link of that name
    leads: photos linked in from a shared store are the user's own choice, while a name
    with ``..`` in the model could point anywhere on any machine that imports it."""
    normal = posixpath.normpath(name.replace("\\", "/"))
    if (normal == "." or posixpath.isabs(normal) or normal == ".." or normal.startswith("../")
            or (len(normal) > 1 and normal[1] == ":")):
        raise ValueError(name)
    return images_dir / normal
