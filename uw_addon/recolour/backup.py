"""Originals kept before anything is replaced: the backup folder, its manifest and lock, relocation and the byte-exact restore."""

from __future__ import annotations

import contextlib
import glob
import json
import os
import shutil
from pathlib import Path

from ..io.files import LockHeld, atomic_write_text, copy_file, exclusive_lock, is_partial, stat_pair
from ..progress import Progress, null_progress
from .options import BACKUP_FOLDER, LOCK, MANIFEST, BackupFolderError, RecolourError, TexturePage

# ---------------------------------------------------------------- the manifest
#
# {"version": 2, "entries": [{"texture", "backup", "original", "written"}]}. Paths are stored
# relative to the manifest's folder, so a copied or moved folder restores its own textures
# (version 1 stored absolute ones: read as they are); in memory they are absolute and resolved, as
# the pages' keys are.


def _absolute(stored: str, base: Path) -> str:
    return str((base / stored).resolve())  # an absolute ``stored`` (version 1) stays itself


def _relative(path, base: Path) -> str:
    try:
        return os.path.relpath(path, base)
    except ValueError:  # Windows: a texture on another drive has no relative path
        return str(path)


def _read_manifest(folder: Path) -> dict:
    try:
        manifest = json.loads((folder / MANIFEST).read_text("utf-8"))
    except FileNotFoundError:
        return {"version": 2, "entries": []}
    base = folder.resolve()
    for entry in manifest["entries"]:
        entry["texture"] = _absolute(entry["texture"], base)
    return manifest


def _write_manifest(folder: Path, manifest: dict) -> None:
    base = folder.resolve()
    out = {"version": 2, "entries": [
        {**{k: v for k, v in e.items() if k != "fresh"}, "texture": _relative(e["texture"], base)}
        for e in manifest["entries"]]}
    atomic_write_text(folder / MANIFEST, json.dumps(out, indent=1))


# ---------------------------------------------------------------- backup and restore

def _keep_original(source: Path, backup: Path) -> None:
    """Backup by hard link (free; our writes replace the inode), else by copy; never over a backup."""
    if backup.exists():
        raise RecolourError(f"{backup}: a backup is already there; it is never overwritten")
    try:
        os.link(source, backup)
    except FileExistsError:
        raise RecolourError(f"{backup}: a backup is already there; it is never overwritten") from None
    except OSError:  # no hard links here (FAT, another device...): a full copy, on disk before we go on
        copy_file(source, backup, fsync=True)


def _is_original(texture: Path, backup: Path) -> bool:
    """The texture still holds the backed-up bytes (the same inode while nothing replaced it)."""
    try:
        return os.path.samefile(texture, backup) or _same_bytes(texture, backup)
    except OSError:
        return False


def _plan_backups(pages, folder: Path) -> dict:
    """The manifest after this run's backups. An existing backup is never replaced: it is kept while
    the texture is our output ("written", noted before it was moved into place) or still the original;
    a texture changed by someone else since gets a new backup under a new name."""
    manifest = _read_manifest(folder)
    entries = {e["texture"]: e for e in manifest["entries"]}
    used = {e["backup"] for e in manifest["entries"]} | {p.name for p in folder.iterdir()}
    for page in pages:
        key = str(page.path.resolve())
        old = entries.get(key)
        now = stat_pair(page.path)
        if old and (folder / old["backup"]).is_file():
            if old.get("written") == now or _is_original(page.path, folder / old["backup"]):
                old["fresh"] = False
                continue
        elif old:  # killed between the manifest and the backup: the texture was never replaced
            old.update(original=now, written=None, fresh=True)
            continue
        number = len(used)
        while f"{number:03d}_{page.path.name}" in used:
            number += 1
        name = f"{number:03d}_{page.path.name}"
        used.add(name)
        entries[key] = {"texture": key, "backup": name, "original": now, "written": None, "fresh": True}
    manifest["entries"] = list(entries.values())
    return manifest


def _remove_partials(page: TexturePage) -> None:
    """Temporary files a killed run left beside this texture (hidden ``.<stem>.*.part<suffix>``)."""
    if page.path is None:
        return
    for leftover in page.path.parent.glob(f".{glob.escape(page.path.stem)}.*"):
        if is_partial(leftover):
            with contextlib.suppress(OSError):
                os.unlink(leftover)


def _make_folder(folder: Path) -> bool:
    """Create ``folder`` (True) or find it there (False); BackupFolderError when neither works."""
    try:
        folder.mkdir(parents=True)
        return True
    except FileExistsError:
        if folder.is_dir():
            return False
        raise BackupFolderError(f"{folder} is not a folder (a file is in the way)") from None
    except OSError as error:
        raise BackupFolderError(f"cannot create the folder {folder} ({error.strerror or error})") from None


@contextlib.contextmanager
def _locked(folder: Path | None, create: bool = False):
    """Hold ``folder``'s lock (:func:`~uw_addon.io.files.exclusive_lock`) for the block: one recolour
    or restore at a time per backup folder; a killed run's lock is free at once.

    ``create``: make the folder first, and remove it again afterwards if it is still empty (made
    for the lock only). Another run doing that may remove it between our mkdir and our open: the
    open then finds no folder, and the mkdir is tried again. A folder that cannot be created or
    written raises BackupFolderError naming it (never a bare OSError).
    """
    if folder is None:
        yield
        return
    lock = folder / LOCK
    made = False
    held = contextlib.ExitStack()
    try:
        for _attempt in range(5):
            if create:
                made = _make_folder(folder)
            try:
                held.enter_context(exclusive_lock(lock))
                break
            except FileNotFoundError:
                if not create:
                    raise BackupFolderError(f"the backup folder {folder} is gone") from None
                continue  # another run removed the empty folder it had made: make it again
            except LockHeld as error:
                who = f"process {error.owner}" if error.owner else "another process"
                raise RecolourError(f"{folder}: another recolour or restore ({who}) is working on these "
                                    "textures; wait for it to finish") from None
            except OSError as error:  # not writable (permissions, a read-only disk...)
                raise BackupFolderError(
                    f"cannot write in the folder {folder} ({error.strerror or error})") from None
        else:
            raise RecolourError(f"{lock}: cannot take the recolour lock (other runs keep removing its folder)")
        with held:
            yield
    finally:
        if made:  # made for the lock only (nothing written, or an error, the lock not taken included)
            with contextlib.suppress(OSError):
                folder.rmdir()  # fails on a folder with anything in it: a backup is never removed


def relocate_backups(old: Path, new: Path) -> list:
    """After a folder of textures moved from ``old`` to ``new`` (a rename keeps sizes and
    times): the manifests inside it name their textures at the new place, so a restore from
    them puts the originals back there, not over whatever now sits at the old paths.
    Returns the manifests found (each written again only if one of its entries changed)."""
    old, new = Path(old).resolve(), Path(new).resolve()
    found = []
    for manifest_path in sorted(new.rglob(f"{BACKUP_FOLDER}/{MANIFEST}")):
        folder = manifest_path.parent
        with _locked(folder):
            manifest, changed = _read_manifest(folder), False
            for entry in manifest["entries"]:
                texture = Path(entry["texture"])
                if texture == old or old in texture.parents:
                    moved = str(new / texture.relative_to(old))
                    changed |= moved != entry["texture"]
                    entry["texture"] = moved
            if changed:
                _write_manifest(folder, manifest)
        found.append(manifest_path)
    return found


def default_backup_dir(path) -> Path:
    return Path(path).resolve().parent / BACKUP_FOLDER


def restore(backup_dir, progress: Progress | None = None, only=None) -> dict:
    """Put the originals listed in ``backup_dir``'s manifest back, byte for byte.

    ``only``: restore just these texture paths (other objects' textures may share the folder).
    Returns ``{"restored": [...], "unchanged": [...], "failed": [{"image", "reason"}]}``.
    """
    progress = progress or null_progress()
    folder = Path(backup_dir)
    if not (folder / MANIFEST).is_file():
        raise RecolourError(f"{folder}: no recolour backup here (no {MANIFEST})")
    with _locked(folder):
        return _restore(folder, progress, only)


def _restore(folder: Path, progress: Progress, only) -> dict:
    manifest = _read_manifest(folder)
    restored, unchanged, failed = [], [], []
    wanted = None if only is None else {str(Path(p).resolve()) for p in only}
    entries = [e for e in manifest["entries"] if wanted is None or e["texture"] in wanted]
    for number, entry in enumerate(entries):
        progress.update(number / max(len(entries), 1), f"restoring {Path(entry['texture']).name}")
        texture, backup = Path(entry["texture"]), folder / entry["backup"]
        if not backup.is_file():
            # Killed between the manifest and the backup: the texture was never written.
            if texture.is_file() and stat_pair(texture) == entry["original"]:
                unchanged.append(str(texture))
            else:
                failed.append({"image": str(texture), "reason": f"backup {backup.name} is missing"})
            continue
        _remove_partials(TexturePage(texture.name, path=texture))
        if texture.is_file() and _same_bytes(texture, backup):
            unchanged.append(str(texture))
            continue
        try:
            copy_file(backup, texture, progress=None)
            shutil.copymode(backup, texture)
        except OSError as error:
            failed.append({"image": str(texture), "reason": f"cannot write ({error.strerror or error})"})
            continue
        entry["written"] = None
        restored.append(str(texture))
    _write_manifest(folder, manifest)
    progress.update(1.0, "restored")
    return {"restored": restored, "unchanged": unchanged, "failed": failed, "backup": str(folder)}


def _same_bytes(a: Path, b: Path) -> bool:
    import filecmp
    return filecmp.cmp(a, b, shallow=False)
