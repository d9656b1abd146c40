"""Atomic writes and copies (uw_addon.io.files): nothing half-written, ordinary permissions."""

import os

import pytest


def test_cancel_stops_copy_and_leaves_no_partial_file(tmp_path):
    from uw_addon.io.files import copy_file
    from uw_addon.progress import Cancelled, Progress
    source = tmp_path / "big.bin"
    source.write_bytes(os.urandom(8 << 20))
    destination = tmp_path / "out" / "big.bin"
    updates = []

    def on_update(fraction, message):
        updates.append(fraction)
        if len(updates) == 3:
            progress.cancel()

    progress = Progress(on_update)
    with pytest.raises(Cancelled):
        copy_file(source, destination, progress, chunk_bytes=1 << 20)
    assert len(updates) == 3  # stopped at the next update after the cancel
    assert updates == sorted(updates) and updates[-1] < 1.0
    assert list((tmp_path / "out").iterdir()) == []

    # Without a cancel the copy is complete and identical.
    copy_file(source, destination, Progress(), chunk_bytes=1 << 20)
    assert destination.read_bytes() == source.read_bytes()
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["big.bin"]


def test_atomic_path_keeps_destination_on_error(tmp_path):
    from uw_addon.io.files import atomic_path
    destination = tmp_path / "photo.jpg"
    destination.write_bytes(b"original")
    with pytest.raises(RuntimeError):
        with atomic_path(destination) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("encoder died")
    assert destination.read_bytes() == b"original"
    assert [p.name for p in tmp_path.iterdir()] == ["photo.jpg"]


def test_atomic_writes_get_ordinary_permissions(tmp_path):
    from uw_addon.io.files import atomic_write_bytes
    umask = os.umask(0o022)
    try:
        atomic_write_bytes(tmp_path / "new.txt", b"x")
        assert (tmp_path / "new.txt").stat().st_mode & 0o777 == 0o644
        existing = tmp_path / "existing.txt"
        existing.write_bytes(b"old")
        existing.chmod(0o640)
        atomic_write_bytes(existing, b"new")
        assert existing.stat().st_mode & 0o777 == 0o640
    finally:
        os.umask(umask)


def test_a_full_disk_or_read_only_folder_is_said_with_the_file_and_what_to_do(tmp_path):
    import errno

    from uw_addon.cli import os_error_message
    from uw_addon.io.files import atomic_path
    destination = tmp_path / "model.glb"
    with pytest.raises(OSError) as raised:
        with atomic_path(destination):
            raise OSError(errno.ENOSPC, "No space left on device")  # as os.write on a full disk
    assert raised.value.filename == str(destination) and not list(tmp_path.iterdir())
    assert os_error_message(raised.value) == (f"{destination}: No space left on device; the disk is full: "
                                              "free some room and run again (a re-run resumes)")
    read_only = OSError(errno.EROFS, "Read-only file system", "/mnt/dive/out")
    assert os_error_message(read_only).endswith("read-only: choose another output folder")
