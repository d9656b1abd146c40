"""Issue 2: layout, the bpy-free core, the CLI, the progress/cancel protocol."""

import os
import subprocess
import sys
import textwrap
import threading

import pytest
from conftest import ROOT, run_cli


def run_python(code: str):
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, cwd=ROOT, timeout=300)


def test_core_import_leaves_bpy_out():
    result = run_python("""
        import sys, pkgutil, importlib
        import uw_addon
        for info in pkgutil.walk_packages(uw_addon.__path__, "uw_addon."):
            importlib.import_module(info.name)
        print("bpy" in sys.modules)
    """)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"


_PNG_CHECK = """
        import numpy as np, cv2
        img = (np.arange(64 * 64 * 3) % 251).astype(np.uint8).reshape(64, 64, 3)
        assert cv2.imwrite({out!r}, img)
        assert (cv2.imread({out!r}) == img).all()
        print("ok")
"""


@pytest.mark.parametrize("load_pycolmap_first", [False, True], ids=["modules only", "then pycolmap"])
def test_png_write_works_after_importing_every_module(tmp_path, load_pycolmap_first):
    """pycolmap loaded before cv2 makes cv2.imwrite(.png) abort (double free).
    Importing every module must not load pycolmap ahead of cv2; nor must the product's own
    way of loading pycolmap (deps) afterwards."""
    out = tmp_path / "after_import.png"
    result = run_python(f"""
        import pkgutil, importlib, sys
        import uw_addon
        for info in pkgutil.walk_packages(uw_addon.__path__, "uw_addon."):
            importlib.import_module(info.name)
        loaded = list(sys.modules)
        assert "pycolmap" not in loaded or ("cv2" in loaded and loaded.index("cv2") < loaded.index("pycolmap")), \
            "a module imports pycolmap before cv2"
        if {load_pycolmap_first!r}:
            from uw_addon import deps
            deps.pycolmap()
    """ + _PNG_CHECK.format(out=str(out)))
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def test_the_import_order_trap_is_real(tmp_path):
    """The control for the test above: plain pycolmap before cv2 does break the PNG write
    in the pinned versions, so the test above guards something."""
    out = tmp_path / "trap.png"
    result = run_python("import pycolmap\n" + textwrap.dedent(_PNG_CHECK.format(out=str(out))))
    assert result.returncode < 0, (result.returncode, result.stderr[-500:])  # killed by a signal (abort)


def test_help_lists_all_six_stages():
    result = run_cli("--help")
    assert result.returncode == 0, result.stderr
    for stage in ("enhance", "reconstruct", "import", "trim", "recolour", "pipeline"):
        assert f"    {stage} " in result.stdout or f"    {stage}\n" in result.stdout, stage


def test_unknown_stage_is_a_usage_error():
    result = run_cli("sharpen")
    assert result.returncode == 2
    assert "invalid choice" in result.stderr


def test_progress_advances_and_maps_sub_ranges():
    from uw_addon.progress import Progress
    seen = []
    progress = Progress(lambda fraction, message: seen.append((round(fraction, 6), message)))
    first, second = progress.sub(0.0, 0.5), progress.sub(0.5, 1.0)
    for i in range(1, 5):
        first.update(i / 4, "first half")
    for i in range(1, 5):
        second.update(i / 4, "second half")
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions)
    assert fractions[0] == pytest.approx(0.125) and fractions[-1] == pytest.approx(1.0)
    assert seen[3] == (0.5, "first half")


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


def test_cancel_from_another_thread_stops_promptly(tmp_path):
    from uw_addon.io.files import copy_file
    from uw_addon.progress import Cancelled, Progress
    source = tmp_path / "big.bin"
    source.write_bytes(b"\0" * (64 << 20))
    progress = Progress()
    outcome = []

    def work():
        try:
            copy_file(source, tmp_path / "copy.bin", progress, chunk_bytes=64 << 10)
            outcome.append("done")
        except Cancelled:
            outcome.append("cancelled")

    thread = threading.Thread(target=work)
    thread.start()
    progress.cancel()
    thread.join(timeout=10)
    assert outcome == ["cancelled"]
    assert not (tmp_path / "copy.bin").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["big.bin"]


def test_work_in_a_child_process_returns_raises_crashes_and_is_killed_on_cancel():
    """run_in_child: what the function returns or raises comes back; a crash is an error
    naming the signal; a cancel kills the child at once (COLMAP's matcher runs there)."""
    import os
    import time

    from uw_addon.progress import Cancelled, Progress, run_in_child
    assert run_in_child(pow, (2, 10), Progress()) == 1024
    with pytest.raises(ValueError, match="x.jpg"):
        run_in_child(int, ("x.jpg",), Progress())
    with pytest.raises(RuntimeError, match="signal 6"):
        run_in_child(os.abort, (), Progress())
    progress = Progress()
    threading.Timer(1.0, progress.cancel).start()
    started = time.monotonic()
    with pytest.raises(Cancelled):
        run_in_child(time.sleep, (60,), progress)
    assert time.monotonic() - started < 3


def test_machine_progress_lines_round_trip():
    import io

    from uw_addon.progress import Progress, StderrReporter, parse_progress_line
    stream = io.StringIO()
    progress = Progress(StderrReporter(machine=True, interval=0, stream=stream))
    progress.update(0.25, "matching features")
    progress.update(1.0, "done")
    parsed = [parse_progress_line(line) for line in stream.getvalue().splitlines()]
    assert parsed == [(0.25, "matching features"), (1.0, "done")]
    assert parse_progress_line("an ordinary log line") is None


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


def test_main_file_runs_as_a_script_like_blender_python(tmp_path):
    # `blender -b --python uw_addon/__main__.py -- <stage>` runs the file with no package:
    # it must load uw_addon from its own folder and take the arguments after "--".
    script = ROOT / "uw_addon" / "__main__.py"
    result = subprocess.run([sys.executable, str(script), "--", "--help"], capture_output=True,
                            text=True, cwd=tmp_path, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "reconstruct" in result.stdout and "recolour" in result.stdout
    result = subprocess.run([sys.executable, str(script), "--version"], capture_output=True,
                            text=True, cwd=tmp_path, timeout=120)
    assert result.returncode == 0 and "uw_addon" in result.stdout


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


def test_pool_workers_exit_when_their_parent_is_killed(tmp_path):
    """A run killed with SIGKILL (no clean-up runs) leaves no idle pool worker behind."""
    import signal
    import time
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent(f"""
        import os, sys, time
        sys.path.insert(0, {str(ROOT)!r})
        from uw_addon.progress import WorkerPool
        if __name__ == "__main__":
            pool = WorkerPool(1)
            print(pool.submit(os.getpid).result(), flush=True)
            time.sleep(60)
    """))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    parent.send_signal(signal.SIGKILL)
    parent.wait(timeout=10)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    os.kill(worker, signal.SIGKILL)
    pytest.fail(f"pool worker {worker} outlived its killed parent by 10 s")
