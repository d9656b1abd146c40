"""The progress/cancel protocol (uw_addon.progress): sub-ranges, a cancel from another thread,
work in a child process, the machine lines, pool workers that die with their parent."""

import os
import subprocess
import sys
import textwrap
import threading

import pytest

from tests.helpers import python_env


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

    from uw_addon.processes import run_in_child
    from uw_addon.progress import Cancelled, Progress
    started = time.monotonic()
    assert run_in_child(pow, (2, 10), Progress()) == 1024
    round_trip = time.monotonic() - started  # a child started, run and joined, on this machine's load
    with pytest.raises(ValueError, match="x.jpg"):
        run_in_child(int, ("x.jpg",), Progress())
    with pytest.raises(RuntimeError, match="signal 6"):
        run_in_child(os.abort, (), Progress())
    progress, cancelled_at = Progress(), []

    def cancel():
        cancelled_at.append(time.monotonic())
        progress.cancel()

    threading.Timer(1.0, cancel).start()
    with pytest.raises(Cancelled):
        run_in_child(time.sleep, (60,), progress)
    stopped = time.monotonic() - cancelled_at[0]
    assert stopped < round_trip + 1.0, (stopped, round_trip)  # killed, not waited for; 1 s for the polls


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


def test_pool_workers_exit_when_their_parent_is_killed(tmp_path):
    """A run killed with SIGKILL (no clean-up runs) leaves no idle pool worker behind."""
    import signal
    import time
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent("""
        import os, time
        from uw_addon.processes import WorkerPool
        if __name__ == "__main__":
            pool = WorkerPool(1)
            print(pool.submit(os.getpid).result(), flush=True)
            time.sleep(60)
    """))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=python_env())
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
