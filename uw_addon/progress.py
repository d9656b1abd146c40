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

Worker processes of our own (:class:`WorkerPool`, :func:`run_in_child`) ignore
Ctrl-C: a terminal sends it to the whole process group, and only the parent turns it
into a cancel and stops its workers.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import multiprocessing
import os
import signal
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


# --- worker processes that leave Ctrl-C to the parent --------------------------------------

@contextlib.contextmanager
def signals_held(signals=(signal.SIGINT,)):
    """Hold ``signals`` back from this thread while it starts child processes.

    A child inherits the mask, so Ctrl-C cannot raise KeyboardInterrupt in it while it
    still imports, before its own code can ignore the signal (a pool worker printed a
    traceback that way). This process still gets the signal: the kernel delivers it to
    another of its threads, or here once the block ends.
    """
    if not hasattr(signal, "pthread_sigmask"):  # Windows: no masks (nor process groups)
        yield
        return
    # Starting the resource tracker unblocks SIGINT and SIGTERM in the calling thread
    # (multiprocessing.resource_tracker.ensure_running): start it first, outside the block.
    from multiprocessing import resource_tracker
    resource_tracker.ensure_running()
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _ignore_signals(signals):
    for sig in signals:
        signal.signal(sig, signal.SIG_IGN)


def _worker_start(initializer, initargs):
    _ignore_signals((signal.SIGINT,))
    if initializer is not None:
        initializer(*initargs)


class WorkerPool(concurrent.futures.ProcessPoolExecutor):
    """A 'spawn' process pool whose workers ignore Ctrl-C (the parent cancels and shuts
    the pool down); ``initializer(*initargs)`` runs in each worker as usual.

    'spawn', not 'fork': the parent may be Blender or hold threads, and a forked copy
    of either is not safe.
    """

    def __init__(self, max_workers: int, initializer=None, initargs=()):
        super().__init__(max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"),
                         initializer=_worker_start, initargs=(initializer, tuple(initargs)))

    def submit(self, fn, /, *args, **kwargs):
        with signals_held():  # the pool starts its workers on submit
            return super().submit(fn, *args, **kwargs)


# The child of run_in_child ignores both: the parent decides, and kills it.
_CHILD_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def run_in_child(function, args, progress: Progress, poll: float = 0.1):
    """``function(*args)`` in a spawned child process that a cancel kills at once.

    For native work that honours no cancel for a long time: the child is killed
    within ``poll`` seconds of ``progress.cancel()`` and :class:`Cancelled` raised. It
    returns what ``function`` returned (picklable), re-raises its exception, and
    raises RuntimeError if the child dies (a native crash). The child ignores Ctrl-C
    and SIGTERM (the parent decides), gets COLMAP's log level from this process, and
    exits if this process dies.
    """
    from . import log
    context = multiprocessing.get_context("spawn")
    receiver, sender = context.Pipe(duplex=False)
    child = context.Process(target=_child_main, args=(sender, function, args, log.verbosity()),
                            daemon=True)
    with signals_held(_CHILD_SIGNALS):
        child.start()
    sender.close()
    try:
        while not receiver.poll(poll):
            progress.check()
        try:
            status, value = receiver.recv()
        except EOFError:  # died without a word
            child.join()
            progress.check()
            code = child.exitcode
            how = f"signal {-code}" if code is not None and code < 0 else f"exit status {code}"
            raise RuntimeError(f"{getattr(function, '__name__', 'the work')} crashed in its child "
                               f"process ({how})") from None
    finally:
        if child.is_alive():
            child.kill()
        child.join()
        receiver.close()
    if status == "error":
        raise value
    return value


def _child_main(sender, function, args, verbosity):
    _ignore_signals(_CHILD_SIGNALS)
    parent = multiprocessing.parent_process()
    if parent is not None:  # orphaned work only wastes cores: follow the parent
        threading.Thread(target=lambda: (parent.join(), os._exit(1)), daemon=True).start()
    from . import log
    log.set_colmap_level(verbosity)
    try:
        outcome = ("ok", function(*args))
    except Exception as error:  # noqa: BLE001 - handed to the parent, which raises it
        outcome = ("error", error)
    try:
        sender.send(outcome)
    except Exception as error:  # noqa: BLE001 - an exception (or result) that does not pickle
        sender.send(("error", RuntimeError(str(outcome[1]) or str(error))))
    sender.close()
