"""Safe file writing: a temporary file in the same folder, then ``os.replace``.

Nothing the product writes is ever left half-written: an exception (a cancel
included) removes the temporary file and leaves the destination as it was.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

# Read once at import: setting the umask (the only way to read it) is process-wide, and
# doing it per write would briefly make other threads' new files world-writable.
_UMASK = os.umask(0o022)
os.umask(_UMASK)


class OutputPathError(ValueError):
    """An output path that cannot be written as asked (a folder where a file goes, or the
    reverse); the message names the path in the way."""


def _file_above(path: Path) -> Path | None:
    """The nearest existing path at or above ``path`` when it is not a folder (None if it is)."""
    while not path.exists() and path.parent != path:
        path = path.parent
    return None if path.is_dir() or not path.exists() else path


def check_output_folder(path) -> Path:
    """``path`` as a folder to write into (made later if need be), or :class:`OutputPathError`
    when it, or a folder above it, is a file: checked before any work, so nothing is made."""
    path = Path(path)
    in_the_way = _file_above(path)
    if in_the_way == path:
        raise OutputPathError(f"{path}: is a file, not a folder")
    if in_the_way is not None:
        raise OutputPathError(f"{path}: {in_the_way} is a file, not a folder")
    return path


def check_output_file(path) -> Path:
    """``path`` as a file to write, or :class:`OutputPathError` when it is a folder, or a
    folder above it is a file."""
    path = Path(path)
    if path.is_dir():
        raise OutputPathError(f"{path}: is a folder, not a file")
    in_the_way = _file_above(path.parent)
    if in_the_way is not None:
        raise OutputPathError(f"{path}: {in_the_way} is a file, not a folder")
    return path


@contextlib.contextmanager
def atomic_path(destination, suffix: str | None = None):
    """Yield a temporary path beside ``destination``; move it into place on success.

    The temporary name keeps the destination's extension (OpenCV picks the
    encoder from it), unless ``suffix`` says otherwise. A destination that is a
    folder is refused before the temporary file is made (``os.replace`` would
    only refuse it at the end, with the work done).
    """
    destination = check_output_file(destination)
    destination.parent.mkdir(parents=True, exist_ok=True)
    if suffix is None:
        suffix = destination.suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{destination.stem}.", suffix=f".part{suffix}",
                               dir=destination.parent)
    os.close(fd)
    # mkstemp makes the file 0600; give it the mode a plain open() would (or the one the
    # file it replaces had), so atomic writes do not quietly make outputs private.
    try:
        mode = destination.stat().st_mode & 0o7777
    except FileNotFoundError:
        mode = 0o666 & ~_UMASK
    os.chmod(tmp, mode)
    try:
        yield Path(tmp)
        os.replace(tmp, destination)
    except OSError as error:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if error.filename is None and error.errno is not None:  # a write on an open file: name its file
            raise OSError(error.errno, error.strerror, str(destination)) from error
        raise
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_synced(path, data: bytes) -> None:
    """Write ``data`` to ``path`` and wait until it is on disk (before a rename puts it in place)."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_bytes(destination, data: bytes) -> None:
    with atomic_path(destination) as tmp:
        write_synced(tmp, data)


def atomic_write_text(destination, text: str) -> None:
    atomic_write_bytes(destination, text.encode("utf-8"))


def stat_pair(path) -> list:
    """[size, mtime in ns]: how a file we wrote is known again (a rename keeps both)."""
    status = os.stat(path)
    return [status.st_size, status.st_mtime_ns]


def is_partial(path) -> bool:
    """True for the temporary files :func:`atomic_path` makes (for cleanup checks)."""
    return ".part" in Path(path).name and Path(path).name.startswith(".")


def copy_file(source, destination, progress=None, chunk_bytes: int = 8 << 20, fsync: bool = False) -> None:
    """Copy ``source`` to ``destination`` atomically, reporting progress per chunk.

    A cancel (``progress.update`` raising) leaves no partial destination file.
    ``fsync``: the copy is on disk before it takes the destination's name.
    """
    source = Path(source)
    total = max(source.stat().st_size, 1)
    done = 0
    with atomic_path(destination) as tmp:
        with open(source, "rb") as src, open(tmp, "wb") as dst:
            while True:
                block = src.read(chunk_bytes)
                if not block:
                    break
                dst.write(block)
                done += len(block)
                if progress is not None:
                    progress.update(done / total, f"copying {source.name}")
        os.utime(tmp, (source.stat().st_atime, source.stat().st_mtime))
        if fsync:
            with open(tmp, "rb+") as f:  # "rb+": Windows refuses to flush a read-only handle
                os.fsync(f.fileno())


def walk_files(folder, suffixes, exclude=(), skip_hidden_folders: bool = False) -> list:
    """Files under ``folder`` whose suffix (any case) is in ``suffixes``, in walk order;
    hidden files skipped, and never into a folder of ``exclude`` (an output folder or
    workspace inside the inputs) or, when asked, a hidden folder."""
    excluded = {Path(e).resolve() for e in exclude}
    found = []
    for root, dirs, names in os.walk(folder):
        root = Path(root)
        dirs[:] = sorted(d for d in dirs if not (skip_hidden_folders and d.startswith("."))
                         and (root / d).resolve() not in excluded)
        found += [root / name for name in names
                  if not name.startswith(".") and Path(name).suffix.lower() in suffixes]
    return found


# ---------------------------------------------------------------- locks

class LockHeld(Exception):
    """Another process holds the lock; ``owner`` is the PID it wrote there (None when unknown)."""

    def __init__(self, path: Path, owner: int | None):
        super().__init__(f"{path} is held by {'process ' + str(owner) if owner else 'another process'}")
        self.path, self.owner = path, owner


if os.name == "nt":
    import msvcrt

    def _try_lock(fd: int) -> bool:
        os.lseek(fd, 0, os.SEEK_SET)
        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
            return True
        except OSError:
            return False

    def _unlock(fd: int) -> None:
        os.lseek(fd, 0, os.SEEK_SET)
        msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)
else:
    import fcntl

    def _try_lock(fd: int) -> bool:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            return False

    def _unlock(fd: int) -> None:
        fcntl.flock(fd, fcntl.LOCK_UN)


def _lock_owner(path: Path) -> int | None:
    try:
        return int(path.read_text("ascii").strip())
    except (OSError, ValueError):  # gone, empty, or (Windows) the locked byte cannot be read
        return None


def _still_named(fd: int, path: Path) -> bool:
    """Whether ``path`` still names the file open as ``fd`` (its last holder may have removed it)."""
    try:
        named, held = os.stat(path), os.fstat(fd)
    except FileNotFoundError:
        return False
    return (named.st_dev, named.st_ino) == (held.st_dev, held.st_ino)


@contextlib.contextmanager
def exclusive_lock(path):
    """Hold an OS-level lock on the file ``path`` for the block, or raise :class:`LockHeld` at once.

    ``fcntl.flock`` (``msvcrt.locking`` on Windows): the operating system lets go when the
    holder ends, however it ends, so a killed run leaves no stale lock to take over. Our PID
    is written inside for the message another process shows. The file is removed on release,
    while still held; a process that opened it just before then locks a file that no longer
    has the name, sees so (:func:`_still_named`) and tries the new one. An ``OSError`` from
    opening the file (no folder, no permission) reaches the caller as it is.
    """
    path = Path(path)
    for _attempt in range(10):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        if not _try_lock(fd):
            os.close(fd)
            raise LockHeld(path, _lock_owner(path))
        if _still_named(fd, path):
            break
        _unlock(fd)
        os.close(fd)
    else:
        raise LockHeld(path, None)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode("ascii"))
        yield path
    finally:
        with contextlib.suppress(OSError):  # Windows: an open file cannot be removed; it stays
            os.unlink(path)
        _unlock(fd)
        os.close(fd)
