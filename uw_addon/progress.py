"""One small protocol for long work: progress, cancel, and how they travel.

Core functions that take time accept ``progress`` (a :class:`Progress`) and call
``progress.update(fraction, message)`` now and then. ``update`` raises
:class:`Cancelled` once somebody called ``cancel()``, so work stops at the next
update; writers use :func:`uw_addon.io.files.atomic_path`, so a cancel never leaves
a half-written file.

The same protocol crosses a process boundary: a child started with
``--progress-lines`` prints one ``PROGRESS <fraction> <message>`` line on stderr per
update (:class:`StderrReporter`), which :func:`parse_progress_line` reads back in the
parent (the Blender operator), and the parent cancels by terminating the child.
Starting and killing processes is :mod:`uw_addon.processes`' part.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import threading
import time
from typing import Callable, Optional

from .deps import pycolmap as _pycolmap

PROGRESS_PREFIX = "PROGRESS "


class Cancelled(Exception):
    """Raised from :meth:`Progress.update` after :meth:`Progress.cancel`."""


class Progress:
    """Thread-safe progress sink with cooperative cancel.

    ``on_update(fraction, message)`` is called for every update (from the
    worker's thread). ``sub(start, end)`` gives a child whose 0..1 maps onto
    start..end of this one and shares its cancel flag; ``sub(start, end, stage)``
    names the stage the child's updates belong to (the pipeline's steps):
    ``on_stage(stage)`` is called when the first update of another stage arrives,
    and :attr:`stage` holds the current one.
    """

    def __init__(self, on_update: Optional[Callable[[float, str], None]] = None,
                 on_stage: Optional[Callable[[str], None]] = None):
        self._on_update = on_update
        self._on_stage = on_stage
        self._cancel_event = threading.Event()
        self._lock = threading.Lock()
        self._root = self
        self.fraction = 0.0
        self.message = ""
        self.stage = ""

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

    def sub(self, start: float, end: float, stage: str = "") -> "Progress":
        return _SubProgress(self, start, end, stage)

    def _enter_stage(self, stage: str) -> None:
        with self._lock:
            changed, self.stage = stage != self.stage, stage
        if changed and self._on_stage is not None:
            self._on_stage(stage)


class _SubProgress(Progress):
    def __init__(self, parent: Progress, start: float, end: float, stage: str = ""):
        super().__init__()
        self._parent = parent
        self._root = parent._root
        self._start = start
        self._span = end - start
        self._stage = stage
        self._cancel_event = parent._cancel_event

    def update(self, fraction: float, message: str = "") -> None:
        if self._stage:  # before the update, so that it is shown under its own stage
            self._root._enter_stage(self._stage)
        fraction = min(max(float(fraction), 0.0), 1.0)
        self.fraction = max(self.fraction, fraction)
        self._parent.update(self._start + self._span * fraction, message)


def null_progress() -> Progress:
    """A progress that reports nowhere (still cancellable)."""
    return Progress()


ETA_WINDOW = 120.0  # seconds of progress the ETA's rate is measured over


# A leap: this much of the bar or more in one update, within LEAP_SECONDS: work done before
# (stages a resumed run skips as up to date, maps it reuses), not a rate to go on.
LEAP, LEAP_SECONDS = 0.01, 0.5


def eta_seconds(history, min_seconds: float = 5.0, min_gain: float = 0.02, window: float = ETA_WINDOW):
    """Seconds left, from ``history``: ``(time, fraction)`` pairs, oldest first.

    The rate is the overall fraction's over about the last ``window`` seconds (a long run's
    stages do not all go at the share of the bar they were given), leaps left out (a
    resumed run jumps over its skipped stages at once: counted, they would promise the
    rest in seconds). ``None`` until that stretch spans ``min_seconds`` and
    ``min_gain`` of the bar: an estimate from less only jumps about.
    """
    if not history:
        return None
    now, fraction = history[-1]
    # From the last point at or before the window's start: a long quiet step (Poisson
    # meshing) that began before it still counts for its time.
    first = max([0] + [i for i, (t, _) in enumerate(history) if t <= now - window])
    recent = history[first:]
    gained = 0.0
    for (t0, f0), (t1, f1) in zip(recent, recent[1:]):
        if not (f1 - f0 >= LEAP and t1 - t0 < LEAP_SECONDS):
            gained += f1 - f0
    elapsed = now - recent[0][0]
    if elapsed < min_seconds or gained < min_gain:
        return None
    return max(0.0, (1.0 - fraction) * elapsed / gained)


def format_duration(seconds) -> str:
    """``'42s'``, ``'3m 07s'``, ``'1h 02m'``; ``'--'`` for ``None``."""
    if seconds is None:
        return "--"
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 3600:
        return f"{seconds // 60}m {seconds % 60:02d}s"
    return f"{seconds // 3600}h {seconds // 60 % 60:02d}m"


class StderrReporter:
    """Prints progress on stderr for the CLI, at most every ``interval`` seconds.

    ``machine=True`` prints the ``PROGRESS <fraction> <message>`` lines that a
    parent process parses; otherwise a human line ``[ 42%] message``, or with
    ``tty=True`` (stderr is a terminal) one bar redrawn in place: the stage, a bar,
    the percentage, the ETA and the message, cut to the terminal's width.
    Text written through :meth:`write` or :meth:`above_bar` (the log's stream and
    ``sys.stderr`` while a command runs) goes above the bar. :meth:`close` ends the
    bar's line.
    """

    def __init__(self, machine: bool = False, interval: float = 0.2, stream=None, tty: bool = False,
                 stage: str = "", clock: Callable[[], float] = time.monotonic):
        self.machine = machine
        self.interval = interval
        self.stream = stream if stream is not None else sys.stderr
        self.tty = tty and not machine
        self.stage = stage
        self._clock = clock
        self._last = 0.0
        self._last_message = None
        self._lock = threading.RLock()
        self._history = [(clock(), 0.0)]  # (time, fraction) since the run began, for the ETA
        self._bar = ""       # the bar line on screen now ("" when there is none)
        self._hidden = ""    # the bar cleared for a line of text not ended yet
        self._fraction, self._message = 0.0, ""

    def set_stage(self, stage: str) -> None:
        """The stage the next updates belong to (``Progress(on_stage=...)``)."""
        with self._lock:
            self.stage = stage
            self._last_message = None  # redraw at the next update, whatever its message

    def __call__(self, fraction: float, message: str) -> None:
        with self._lock:
            now = self._clock()
            if self.tty:
                self._history.append((now, fraction))
                while len(self._history) > 2 and self._history[1][0] < now - ETA_WINDOW:
                    del self._history[0]
            if fraction < 1.0 and message == self._last_message and now - self._last < self.interval:
                return
            self._last, self._last_message = now, message
            if self.tty:
                self._fraction, self._message = fraction, message
                if not self._hidden:  # else drawn when that line of text ends
                    self._draw()
                return
            if self.machine:
                line = f"{PROGRESS_PREFIX}{fraction:.4f} {message}"
            else:
                line = f"[{fraction * 100:5.1f}%] {message}"
            print(line, file=self.stream, flush=True)

    def bar_line(self, columns: int) -> str:
        """The bar as drawn now, at most ``columns - 1`` characters (the last column
        of a terminal wraps on some)."""
        eta = eta_seconds(self._history)
        head = f"{self.stage:<12} " if self.stage else ""
        tail = f" {self._fraction * 100:5.1f}%  ETA {format_duration(eta):<7} "
        width = max(10, min(30, columns - 1 - len(head) - len(tail) - 20))
        filled = int(round(self._fraction * width))
        line = f"{head}[{'#' * filled}{'-' * (width - filled)}]{tail}{self._message}"
        return line[:max(columns - 1, 1)]

    def _columns(self) -> int:
        try:  # stderr's own size: stdout may be a pipe (--json | jq)
            return os.get_terminal_size(self.stream.fileno()).columns
        except (AttributeError, ValueError, OSError):
            return shutil.get_terminal_size().columns

    def _draw(self) -> None:
        self._bar = self.bar_line(self._columns())
        self.stream.write(f"\r{self._bar}\x1b[K")
        self.stream.flush()

    def write(self, text: str) -> None:
        """``text`` above the bar: the bar's line is cleared, and drawn again once the
        text ends a line (``print`` writes the line and its newline apart)."""
        with self._lock:
            if not text:
                return
            if self._bar:
                self.stream.write("\r\x1b[K")
                self._hidden, self._bar = self._bar, ""
            self.stream.write(text)
            if self._hidden and text.endswith("\n"):
                self._hidden = ""
                self._draw()
            self.stream.flush()

    def flush(self) -> None:
        self.stream.flush()

    def above_bar(self):
        """A text stream for ``sys.stderr`` and the log while the bar is up: what is written
        to it goes above the bar (other attributes are stderr's own: fileno, isatty)."""
        return _AboveBar(self)

    def close(self) -> None:
        """Leave the last bar on screen and end its line."""
        with self._lock:
            if self._bar:
                self.stream.write("\n")
                self.stream.flush()
                self._bar = ""


class _AboveBar:
    def __init__(self, reporter: StderrReporter):
        self._reporter = reporter

    def write(self, text: str) -> int:
        self._reporter.write(text)
        return len(text)

    def flush(self) -> None:
        self._reporter.flush()

    def __getattr__(self, name):
        return getattr(self._reporter.stream, name)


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
    token = _pycolmap().CancellationToken()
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
