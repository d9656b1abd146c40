"""One small protocol for long work: progress, cancel, and how they travel.

Core functions that take time accept ``progress`` (a :class:`Progress`) and call
``progress.update(fraction, message)`` now and then. ``update`` raises
:class:`Cancelled` once somebody called ``cancel()``, so work stops at the next
update; writers use :func:`uw_addon.io.files.atomic_path`, so a cancel never leaves
a half-written file.

The same protocol crosses a process boundary: a child started with
``--progress-lines`` prints one ``PROGRESS <fraction> <message>`` line on stderr per
update, which :func:`parse_progress_line` reads back in the parent (the Blender
operator), and the parent cancels by terminating the child.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from typing import Callable, Optional

PROGRESS_PREFIX = "PROGRESS "


class Cancelled(Exception):
    """Raised from :meth:`Progress.update` after :meth:`Progress.cancel`."""


class Progress:
    """Thread-safe progress sink with cooperative cancel.

    ``on_update(fraction, message)`` is called for every update (from the
    worker's thread). ``sub(start, end)`` gives a child whose 0..1 maps onto
    start..end of this one and shares its cancel flag.
    """

    def __init__(self, on_update: Optional[Callable[[float, str], None]] = None):
        self._on_update = on_update
        self._cancel_event = threading.Event()
        self._lock = threading.Lock()
        self.fraction = 0.0
        self.message = ""

    @property
    def cancelled(self) -> bool:
        return self._cancel_event.is_set()

    def cancel(self) -> None:
        self._cancel_event.set()

    def wait_for_cancel(self, timeout: float) -> bool:
        """Block up to ``timeout`` seconds; True once a cancel was asked for."""
        return self._cancel_event.wait(timeout)

    def check(self) -> None:
        """Raise :class:`Cancelled` if a cancel was asked for."""
        if self._cancel_event.is_set():
            raise Cancelled("cancelled by the user")

    def update(self, fraction: float, message: str = "") -> None:
        self.check()
        fraction = min(max(float(fraction), 0.0), 1.0)
        with self._lock:
            # Progress never runs backwards: a display that jumps back looks broken.
            self.fraction = max(self.fraction, fraction)
            if message:
                self.message = message
            fraction, message = self.fraction, self.message
        if self._on_update is not None:
            self._on_update(fraction, message)

    def sub(self, start: float, end: float) -> "Progress":
        return _SubProgress(self, start, end)


class _SubProgress(Progress):
    def __init__(self, parent: Progress, start: float, end: float):
        super().__init__()
        self._parent = parent
        self._start = start
        self._span = end - start
        self._cancel_event = parent._cancel_event

    def update(self, fraction: float, message: str = "") -> None:
        fraction = min(max(float(fraction), 0.0), 1.0)
        self.fraction = max(self.fraction, fraction)
        self._parent.update(self._start + self._span * fraction, message)


def null_progress() -> Progress:
    """A progress that reports nowhere (still cancellable)."""
    return Progress()


class StderrReporter:
    """Prints progress on stderr for the CLI, at most every ``interval`` seconds.

    ``machine=True`` prints the ``PROGRESS <fraction> <message>`` lines that a
    parent process parses; otherwise a human line ``[ 42%] message``.
    """

    def __init__(self, machine: bool = False, interval: float = 0.2, stream=None):
        self.machine = machine
        self.interval = interval
        self.stream = stream if stream is not None else sys.stderr
        self._last = 0.0
        self._last_message = None

    def __call__(self, fraction: float, message: str) -> None:
        now = time.monotonic()
        if fraction < 1.0 and message == self._last_message and now - self._last < self.interval:
            return
        self._last, self._last_message = now, message
        if self.machine:
            line = f"{PROGRESS_PREFIX}{fraction:.4f} {message}"
        else:
            line = f"[{fraction * 100:5.1f}%] {message}"
        print(line, file=self.stream, flush=True)


def parse_progress_line(line: str):
    """``(fraction, message)`` for a machine progress line, else ``None``."""
    if not line.startswith(PROGRESS_PREFIX):
        return None
    rest = line[len(PROGRESS_PREFIX):].rstrip("\n")
    number, _, message = rest.partition(" ")
    try:
        return float(number), message
    except ValueError:
        return None


@contextlib.contextmanager
def cancellation_token(progress: Progress):
    """A pycolmap CancellationToken that fires when ``progress`` is cancelled
    (from another thread), so long native calls stop early; raises Cancelled after."""
    from .deps import pycolmap
    token = pycolmap().CancellationToken()
    done = threading.Event()

    def watch():
        while not done.wait(0.2):
            if progress.cancelled:
                token.cancel()
                return

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        yield token
    except InterruptedError:  # how pycolmap stops on a cancelled token
        progress.check()
        raise
    finally:
        done.set()
        watcher.join()
    progress.check()
