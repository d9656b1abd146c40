"""Originals kept before anything is replaced: the backup folder, its manifest and lock, relocation and the byte-exact restore."""

from __future__ import annotations

import contextlib
import filecmp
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
# {"version": 2, "entries": [{"texture", "backup", "original", "written"}], "run": {...}}. Paths are
# stored relative to the manifest's folder, so a copied or moved folder restores its own textures
# (version 1 stored absolute ones: read as they are); in memory they are absolute and resolved, as
# the pages' keys are. "run" records the last run: while it is "started", each of its textures has a
# file here with its bytes from before the run ("before": its backup, or a before_* hard link when
# it was an earlier run's output) and "folders" names every backup folder of the run, so the next
# run can settle the whole of it first (:func:`settle_interrupted`).

RUN_STARTED, RUN_COMPLETE, RUN_UNDONE = "started", "complete", "undone"
BEFORE_PREFIX = "before_"  # backups are named NNN_<texture name>: never the same name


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
    run = manifest.get("run")
    if run:
        for item in run.get("textures", ()):
            item["texture"] = _absolute(item["texture"], base)
        run["folders"] = [Path(_absolute(f, base)) for f in run.get("folders", ())]
    return manifest


def write_manifest(folder: Path, manifest: dict) -> None:
    base = folder.resolve()
    out = {"version": 2, "entries": [
        {**{k: v for k, v in e.items() if k not in ("fresh", "before")}, "texture": _relative(e["texture"], base)}
        for e in manifest["entries"]]}
    run = manifest.get("run")
    if run and run["state"] == RUN_STARTED:
        out["run"] = {**run, "folders": [_relative(f, base) for f in run["folders"]],
                      "textures": [{**item, "texture": _relative(item["texture"], base)} for item in run["textures"]]}
    elif run:  # a settled run: nothing of it is needed any more
        out["run"] = {"state": run["state"], "id": run["id"]}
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
    a texture changed by someone else since gets a new backup under a new name.

    Each entry of a page also gets "before": the file that will hold the page's bytes from before
    this run (its backup, or a before_* link to make when the page is an earlier run's output)."""
    manifest = _read_manifest(folder)
    entries = {e["texture"]: e for e in manifest["entries"]}
    used = {e["backup"] for e in manifest["entries"]} | {p.name for p in folder.iterdir()}
    for page in pages:
        key = str(page.path.resolve())
        old = entries.get(key)
        now = stat_pair(page.path)
        if old and (folder / old["backup"]).is_file():
            if old.get("written") == now:
                old.update(fresh=False, before=BEFORE_PREFIX + old["backup"])
                continue
            if _is_original(page.path, folder / old["backup"]):
                old.update(fresh=False, before=old["backup"], written=None)
                continue
        elif old:  # killed between the manifest and the backup: the texture was never replaced
            old.update(original=now, written=None, fresh=True, before=old["backup"])
            continue
        number = len(used)
        while f"{number:03d}_{page.path.name}" in used:
            number += 1
        name = f"{number:03d}_{page.path.name}"
        used.add(name)
        entries[key] = {"texture": key, "backup": name, "original": now, "written": None, "fresh": True,
                        "before": name}
    manifest["entries"] = list(entries.values())
    return manifest


def _remove_before_copies(folder: Path) -> None:
    for leftover in folder.glob(f"{BEFORE_PREFIX}*"):
        with contextlib.suppress(OSError):
            os.unlink(leftover)


def close_run(folder: Path, manifest: dict, state: str) -> None:
    """The run is settled (``state``): the manifest says so first, then the before_* copies go."""
    manifest["run"] = {"state": state, "id": manifest["run"]["id"]}
    write_manifest(folder, manifest)
    _remove_before_copies(folder)


def back_up(pages: list, folder: Path, run: dict) -> dict:
    """Manifest first (the run "started"), then hard links of the originals and of each page as it
    is before this run: restorable, and the run undoable, whatever happens next."""
    manifest = _plan_backups(pages, folder)
    by_texture = {e["texture"]: e for e in manifest["entries"]}
    items = {}
    for page in pages:
        entry = by_texture[str(page.path.resolve())]
        ours = entry["before"].startswith(BEFORE_PREFIX)  # an earlier run's output, known by "written"
        items[entry["texture"]] = {"texture": entry["texture"], "before": entry["before"],
                                   "written": entry["written"] if ours else None}
    manifest["run"] = {"state": RUN_STARTED, **run, "textures": list(items.values())}
    _remove_before_copies(folder)  # left by a kill just after an earlier run was settled
    write_manifest(folder, manifest)
    for page in pages:
        _remove_partials(page)
        entry = by_texture[str(page.path.resolve())]
        if entry.pop("fresh", False):
            _keep_original(page.path, folder / entry["backup"])
        before = entry.pop("before", entry["backup"])
        if before != entry["backup"]:
            _keep_original(page.path, folder / before)
    _sync_folder(folder)
    return manifest


def _sync_folder(folder: Path) -> None:
    """The backups' directory entries reach the disk before any texture is replaced (POSIX only)."""
    if os.name == "nt":
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ---------------------------------------------------------------- an interrupted run

def _started_run(folder: Path) -> dict | None:
    """``folder``'s manifest when it records a run that never finished, else None."""
    if not (folder / MANIFEST).is_file():
        return None
    manifest = _read_manifest(folder)
    return manifest if (manifest.get("run") or {}).get("state") == RUN_STARTED else None


def _replaced(entries: dict, item: dict) -> bool:
    """The run moved its new file over this texture: "written" was changed to the new file's size
    and mtime (after every copy from before was made, before any replace), and the texture has
    them (a rename keeps both)."""
    entry = entries.get(item["texture"])
    if entry is None or entry.get("written") in (None, item["written"]):
        return False  # killed before the new files were noted: nothing was replaced
    try:
        return stat_pair(item["texture"]) == entry["written"]
    except OSError:  # the texture is gone
        return False


def interrupted_run(folder, lock=None) -> dict:
    """{backup folder: manifest} of the unfinished run recorded in ``folder``, with the run's other
    folders that still record it; empty when there is none. ``lock(other)`` is called before an
    other folder is read (None: read without its lock, as a dry run does)."""
    folder = Path(folder).resolve()
    manifest = _started_run(folder)
    if manifest is None:
        return {}
    group = {folder: manifest}
    for other in manifest["run"]["folders"]:
        if other in group or not (other / MANIFEST).is_file():
            continue
        if lock is not None:
            lock(other)
        found = _started_run(other)
        if found is not None and found["run"]["id"] == manifest["run"]["id"]:
            group[other] = found
    return group


def every_texture_replaced(group: dict) -> bool:
    return all(_replaced({e["texture"]: e for e in manifest["entries"]}, item)
               for manifest in group.values() for item in manifest["run"]["textures"])


def replaced_textures(group: dict) -> dict:
    """{texture: its file from before the run} of every texture the run replaced."""
    found = {}
    for folder, manifest in group.items():
        entries = {e["texture"]: e for e in manifest["entries"]}
        found.update((item["texture"], folder / item["before"]) for item in manifest["run"]["textures"]
                     if _replaced(entries, item))
    return found


def settle_interrupted(folder, lock=None) -> tuple:
    """Settle a run recorded in ``folder`` that never finished (killed, or a failure among its
    replaces), with all its folders, before anything else: kept as finished when it had replaced
    every texture, else every texture it replaced gets its bytes from before the run back. So no
    run measures a mix of recoloured and not recoloured pages, and none is left after it.

    Call with ``folder``'s lock held; ``lock(other)`` takes the lock of another folder of the run.
    Returns (a line saying what was done, or None; the textures put back).
    """
    group = interrupted_run(folder, lock)
    if not group:
        return None, []
    total = sum(len(m["run"]["textures"]) for m in group.values())
    where = ", ".join(map(str, group))
    if every_texture_replaced(group):
        for other, manifest in group.items():
            close_run(other, manifest, RUN_COMPLETE)
        return (f"an interrupted recolour had replaced all {total} of its textures: kept as finished "
                f"({where})"), []
    put_back = []
    for other, manifest in group.items():
        put_back += _undo(other, manifest)
    return (f"an interrupted recolour was undone first: {len(put_back)} of its {total} textures put back "
            f"as they were before it ({where})"), put_back


def _undo(folder: Path, manifest: dict) -> list:
    entries = {e["texture"]: e for e in manifest["entries"]}
    put_back = []
    for item in manifest["run"]["textures"]:
        texture, before, entry = Path(item["texture"]), folder / item["before"], entries.get(item["texture"])
        if entry is None or not before.is_file():
            continue  # killed before this texture's copy was made: it was never replaced
        _remove_partials(TexturePage(texture.name, path=texture))
        if _replaced(entries, item):
            try:
                copy_file(before, texture)
                shutil.copymode(before, texture)
            except OSError as error:
                raise RecolourError(f"{texture}: cannot put back its state from before an interrupted "
                                    f"recolour ({error.strerror or error})") from None
            put_back.append(str(texture))
        if item["written"] is None:  # the original: known by its backup's bytes
            entry["written"] = None
        else:  # an earlier run's output, known again by its size and mtime (new ones once copied back)
            entry["written"] = stat_pair(texture) if _is_original(texture, before) else item["written"]
    close_run(folder, manifest, RUN_UNDONE)
    return put_back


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
def locked(folder: Path | None, create: bool = False):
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
        with locked(folder):
            manifest, changed = _read_manifest(folder), False
            for entry in manifest["entries"]:
                texture = Path(entry["texture"])
                if texture == old or old in texture.parents:
                    moved = str(new / texture.relative_to(old))
                    changed |= moved != entry["texture"]
                    entry["texture"] = moved
            if changed:
                write_manifest(folder, manifest)
        found.append(manifest_path)
    return found


def default_backup_dir(path) -> Path:
    return Path(path).resolve().parent / BACKUP_FOLDER


def restore(backup_dir, progress: Progress | None = None, only=None) -> dict:
    """Put the originals listed in ``backup_dir``'s manifest back, byte for byte.

    ``only``: restore just these texture paths (other objects' textures may share the folder).
    An interrupted run recorded there is settled first (:func:`settle_interrupted`), so the
    textures left out of ``only`` are not left half recoloured.
    Returns ``{"restored": [...], "unchanged": [...], "failed": [{"image", "reason"}], "warnings": [...],
    "undone": [...]}`` (``undone``: the textures of an interrupted run that were put back first).
    """
    progress = progress or null_progress()
    folder = Path(backup_dir)
    if not (folder / MANIFEST).is_file():
        raise RecolourError(f"{folder}: no recolour backup here (no {MANIFEST})")
    with locked(folder), contextlib.ExitStack() as others:
        held = {folder.resolve()}

        def lock(other: Path):
            if other not in held:
                others.enter_context(locked(other))
                held.add(other)

        line, undone = settle_interrupted(folder, lock)
        summary = _restore(folder, progress, only)
        summary["warnings"] = [line] if line else []
        summary["undone"] = [str(path) for path in undone]  # an interrupted run's textures, put back first
        return summary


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
    write_manifest(folder, manifest)
    progress.update(1.0, "restored")
    return {"restored": restored, "unchanged": unchanged, "failed": failed, "backup": str(folder)}


def _same_bytes(a: Path, b: Path) -> bool:
    return filecmp.cmp(a, b, shallow=False)
