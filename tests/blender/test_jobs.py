"""Issue 2: the operators' job runner: child processes report progress, errors and cancel."""

import pytest

from uw_addon.progress import Cancelled, Progress


def test_child_process_reports_a_failed_stage_as_an_error(extension):
    from uw_photogrammetry.operators.jobs import ChildProcessFailed, child_process_work
    work = child_process_work(["import", "/nonexistent/model"])
    with pytest.raises(ChildProcessFailed) as error:
        work(Progress())
    assert "/nonexistent/model" in str(error.value)



def test_child_process_progress_and_cancel_leave_no_partial_file(extension, tmp_path):
    """The UI's path: a real stage (enhance) in a child process reports progress to the
    parent; cancelling terminates it, and the output folder holds only complete photos."""
    import cv2
    import numpy as np
    from uw_addon.io.images import read_image
    from uw_photogrammetry.operators.jobs import child_process_work
    src = tmp_path / "photos"
    src.mkdir()
    rng = np.random.default_rng(0)
    for i in range(40):
        cv2.imwrite(str(src / f"p{i:02d}.jpg"), rng.integers(0, 255, (1200, 1600, 3), np.uint8))
    out = tmp_path / "enhanced"
    seen = []

    def on_update(fraction, message):
        seen.append(fraction)
        if len(seen) == 3:
            progress.cancel()

    progress = Progress(on_update)
    with pytest.raises(Cancelled):
        child_process_work(["enhance", str(src), "--out", str(out)])(progress)
    assert len(seen) >= 3 and seen == sorted(seen)
    written = sorted(out.iterdir()) if out.exists() else []
    assert len([p for p in written if p.suffix == ".jpg"]) < 40  # it really stopped early
    for path in written:
        assert not path.name.startswith("."), f"partial file left: {path.name}"
        if path.suffix == ".jpg":
            assert read_image(path).shape == (1200, 1600, 3)  # complete, decodable



def test_cancel_terminates_a_silent_child_at_once(extension):
    """A COLMAP phase can print nothing for minutes: the cancel must not wait for a line."""
    import sys
    import threading
    import time
    from uw_photogrammetry.operators.jobs import run_child
    started = time.monotonic()
    assert run_child([sys.executable, "-c", "print('{\"ok\": 1}')"], Progress(), name="quick") == {"ok": 1}
    round_trip = time.monotonic() - started  # a child started, read and reaped, on this machine's load
    progress, cancelled_at = Progress(), []

    def cancel():
        cancelled_at.append(time.monotonic())
        progress.cancel()

    threading.Timer(1.0, cancel).start()
    with pytest.raises(Cancelled):
        run_child([sys.executable, "-c", "import time; time.sleep(120)"], progress, name="sleep")
    stopped = time.monotonic() - cancelled_at[0]
    assert stopped < round_trip + 1.0, (stopped, round_trip)  # terminated, not waited for; 1 s for the polls


def test_a_crashed_child_is_an_error_naming_the_signal(extension):
    import sys
    from uw_photogrammetry.operators.jobs import ChildProcessFailed, run_child
    code = "import os, signal, sys; print('{\"ok\": 1}', flush=True); os.kill(os.getpid(), signal.SIGSEGV)"
    with pytest.raises(ChildProcessFailed, match="crashed"):
        run_child([sys.executable, "-c", code], Progress(), name="crash")
