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
