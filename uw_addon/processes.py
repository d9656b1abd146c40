"""Processes of our own that leave Ctrl-C to the parent, and the memory the work may take.

:class:`WorkerPool` (a process pool) and :func:`run_in_child` (one child that a cancel
kills at once) start their processes with Ctrl-C held back and have them ignore it: a
terminal sends it to the whole process group, and only the parent turns it into a
cancel (:class:`~uw_addon.progress.Cancelled`) and stops its workers. Both use 'spawn',
not 'fork': the parent may be Blender or hold threads, and a forked copy of either is
not safe.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import multiprocessing
import os
import signal
import threading
from multiprocessing import resource_tracker

from . import log
from .progress import Progress


@contextlib.contextmanager
def signals_held(signals=(signal.SIGINT,)):
    """Hold ``signals`` back from this thread while it starts child processes.

    A child inherits the mask, so Ctrl-C cannot raise KeyboardInterrupt in it (and print a
    traceback) while it still imports, before its own code can ignore the signal. This process still gets the signal: the kernel delivers it to
    another of its threads, or here once the block ends.
    """
    if not hasattr(signal, "pthread_sigmask"):  # Windows: no masks (nor process groups)
        yield
        return
    # Starting the resource tracker unblocks SIGINT and SIGTERM in the calling thread
    # (multiprocessing.resource_tracker.ensure_running): start it first, outside the block.
    resource_tracker.ensure_running()
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def available_memory() -> int | None:
    """Bytes the system can still give the work (Linux's MemAvailable; None where unknown):
    what a stage sizes its threads or pages by."""
    try:
        with open("/proc/meminfo", encoding="ascii") as stream:
            for line in stream:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _ignore_signals(signals):
    for sig in signals:
        signal.signal(sig, signal.SIG_IGN)


def _follow_parent():
    """Exit when the parent process dies (a kill -9 of a run): orphaned work only wastes
    cores, and an idle pool worker would wait for its tasks forever."""
    parent = multiprocessing.parent_process()
    if parent is not None:
        threading.Thread(target=lambda: (parent.join(), os._exit(1)), daemon=True).start()


def _worker_start(initializer, initargs):
    _ignore_signals((signal.SIGINT,))
    _follow_parent()
    if initializer is not None:
        initializer(*initargs)


class WorkerPool(concurrent.futures.ProcessPoolExecutor):
    """A 'spawn' process pool whose workers ignore Ctrl-C (the parent cancels and shuts
    the pool down); ``initializer(*initargs)`` runs in each worker as usual."""

    def __init__(self, max_workers: int, initializer=None, initargs=()):
        super().__init__(max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"),
                         initializer=_worker_start, initargs=(initializer, tuple(initargs)))

    def submit(self, fn, /, *args, **kwargs):
        with signals_held():  # the pool starts its workers on submit
            return super().submit(fn, *args, **kwargs)


# The child of run_in_child ignores both: the parent decides, and kills it.
_CHILD_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def run_in_child(function, args, progress: Progress, poll: float = 0.1, child_progress: bool = False):
    """``function(*args)`` in a spawned child process that a cancel kills at once.

    For native work that honours no cancel for a long time: the child is killed within
    ``poll`` seconds of ``progress.cancel()`` and :class:`~uw_addon.progress.Cancelled`
    raised. It returns what ``function`` returned (picklable), re-raises its exception,
    and raises RuntimeError if the child dies (a native crash). The child ignores Ctrl-C
    and SIGTERM (the parent decides), gets COLMAP's log level from this process, and
    exits if this process dies. With ``child_progress``, ``function`` gets a
    :class:`~uw_addon.progress.Progress` as its last argument, whose updates reach
    ``progress`` here.
    """
    context = multiprocessing.get_context("spawn")
    receiver, sender = context.Pipe(duplex=False)
    child = context.Process(target=_child_main,
                            args=(sender, function, args, log.verbosity(), child_progress), daemon=True)
    with signals_held(_CHILD_SIGNALS):
        child.start()
    sender.close()
    try:
        while True:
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
            if status != "progress":
                break
            progress.update(*value)
    finally:
        if child.is_alive():
            child.kill()
        child.join()
        receiver.close()
    if status == "error":
        raise value
    return value


def _child_main(sender, function, args, verbosity, child_progress):
    _ignore_signals(_CHILD_SIGNALS)
    _follow_parent()
    log.set_colmap_level(verbosity)
    if child_progress:
        args = (*args, Progress(on_update=lambda fraction, message: sender.send(("progress", (fraction, message)))))
    try:
        outcome = ("ok", function(*args))
    except Exception as error:  # noqa: BLE001 - handed to the parent, which raises it
        outcome = ("error", error)
    try:
        sender.send(outcome)
    except Exception as error:  # noqa: BLE001 - an exception (or result) that does not pickle
        sender.send(("error", RuntimeError(str(outcome[1]) or str(error))))
    sender.close()
