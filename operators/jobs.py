"""Running long work from Blender's UI without freezing it.

:class:`JobOperator` is a mixin for modal operators: ``start_job`` runs ``work``
(a function taking a :class:`Progress`) in a worker thread, shows progress in the
status bar, cancels on Esc, and calls ``finish(context, result)`` on the main
thread, the only place that touches Blender data. In background mode (``-b``)
there is no event loop, so the same work runs synchronously.

Native code that can crash (pycolmap on bad input) goes through
:func:`child_process_work`: the stage runs as ``python -m uw_addon <stage>`` in a
child process with Blender's own Python, so a crash there is an error message,
not a lost Blender session.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import traceback
from pathlib import Path

import bpy

from ..uw_addon.io.files import atomic_write_text
from ..uw_addon.progress import Cancelled, Progress, StderrReporter, parse_progress_line

EXTENSION_ROOT = Path(__file__).resolve().parent.parent


class ChildProcessFailed(RuntimeError):
    """The child process reported an error, crashed or stopped; the message says which."""


def child_process_work(stage_argv, log_file=None):
    """A ``work`` function that runs ``python -m uw_addon <stage_argv> --json`` in a child.
    With ``log_file``, the child runs ``--verbose`` (COLMAP's INFO lines too) and its whole
    log goes into that file, an error's included."""

    def work(progress: Progress):
        argv = [sys.executable, "-m", "uw_addon", *stage_argv, "--json", "--progress-lines"]
        if log_file is not None:
            argv.append("--verbose")
        result = run_child(argv, progress, name=stage_argv[0], log_file=log_file)
        if result.get("cancelled"):
            raise Cancelled("cancelled")
        if "error" in result:
            raise ChildProcessFailed(result["error"])
        return result

    return work


def run_child(argv, progress: Progress, name: str, log_file=None) -> dict:
    """Run ``argv``, feed its ``PROGRESS`` lines to ``progress``, return the last JSON object
    it printed on stdout. A cancel terminates the child at once, even while it prints
    nothing (one COLMAP phase can be silent for minutes), and raises :class:`Cancelled`."""
    env = dict(os.environ)
    # The child sees what we see: the extension root (for ``uw_addon``) and the
    # bundled wheels' site-packages that Blender put on our path.
    paths = [str(EXTENSION_ROOT)] + [p for p in sys.path if p and not _is_blender_scripts_path(p)]
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
    env["PYTHONNOUSERSITE"] = "1"
    child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=env, cwd=str(EXTENSION_ROOT))
    stdout_lines, stderr_tail = [], []
    terminated = threading.Event()

    def read_stdout():
        for line in child.stdout:
            stdout_lines.append(line)

    def terminate_on_cancel():
        while child.poll() is None:
            if progress.wait_for_cancel(0.2):
                terminated.set()
                child.terminate()  # the CLI turns SIGTERM into a clean cancel
                try:
                    child.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    child.kill()
                return

    threads = [threading.Thread(target=read_stdout, daemon=True),
               threading.Thread(target=terminate_on_cancel, daemon=True)]
    for thread in threads:
        thread.start()
    log_lines = []
    for line in child.stderr:
        if log_file is not None:
            log_lines.append(line)  # all of it, progress included: what happened when
        parsed = parse_progress_line(line)
        if parsed is None:
            stderr_tail = (stderr_tail + [line.rstrip()])[-20:]
        else:
            try:
                progress.update(*parsed)
            except Cancelled:  # the watcher terminates the child; keep draining its pipe till then
                pass
    child.wait()
    for thread in threads:
        thread.join(timeout=15)
    if log_file is not None:
        _write_log(Path(log_file), log_lines)
    if terminated.is_set():
        progress.check()  # raises Cancelled (the caller's own class)
    detail = "\n".join(stderr_tail[-5:]) or "no message"
    if child.returncode < 0:  # killed by a signal: a native crash, whatever it printed before
        raise ChildProcessFailed(f"'{name}' crashed (signal {-child.returncode}): {detail}")
    for line in reversed(stdout_lines):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                pass
    raise ChildProcessFailed(f"'{name}' stopped (exit status {child.returncode}): {detail}")


def _write_log(path: Path, lines) -> None:
    """The child's log as ``path`` (its folder made if the run did not make it), atomically."""
    atomic_write_text(path, "".join(lines))


def _is_blender_scripts_path(path: str) -> bool:
    """Blender's own ``scripts/`` folders (startup, modules, add-ons) hold a ``bpy`` package
    that only works inside Blender: a child Python must not see them."""
    return "scripts" in Path(path).parts


def report_error(operator, title: str, error: BaseException) -> None:
    """One line for the user (the error's own message names the file and the problem); the
    full traceback on Blender's console (stderr), for a bug report."""
    traceback.print_exception(error, file=sys.stderr)
    operator.report({"ERROR"}, f"{title}: {error or type(error).__name__}")


class JobOperator:
    """Mixin for a modal operator that runs one job. Subclasses implement
    ``finish(context, result)`` and call ``self.start_job(context, work, title)``.

    Adjust Last Operation (F9, the redo panel of an operator with REGISTER and UNDO) is
    Undo, then ``execute`` again with the changed arguments (``options.is_repeat`` true: "run
    from the 'Adjust Last Operation' panel"; ``Operator.is_repeat()`` is no such test, Blender's
    WM_operator_is_repeat is true whenever the last operator was of the same type), and it
    expects the operator to be done when ``execute`` returns: a modal job cannot be redone.
    So a repeat runs the job in the foreground (Blender waits, Esc does not cancel), which
    suits a job of seconds that only changes the scene; a subclass whose job writes files
    Undo cannot bring back, or takes minutes, gives ``no_redo_reason`` and a repeat stops
    with that message instead."""

    no_redo_reason = None  # why Adjust Last Operation cannot re-run this job; None: it can
    _timer = None
    _thread = None
    _progress = None
    _outcome = None

    def invoke(self, context, event):  # from the UI as from a script: execute starts the job
        return self.execute(context)

    def refused_redo(self, title: str) -> bool:
        """True (and reported) when this run is a redo the job cannot make (``no_redo_reason``):
        :meth:`start_job` asks it first; an ``execute`` that prepares files can ask it before."""
        if self.options.is_repeat and self.no_redo_reason:
            self.report({"ERROR"}, f"{title} cannot be adjusted after it ran: {self.no_redo_reason}; "
                                   "set the options in the panel and run it again")
            return True
        return False

    def start_job(self, context, work, title: str):
        self._title = title
        repeat = self.options.is_repeat
        if self.refused_redo(title):
            return {"CANCELLED"}
        if bpy.app.background or context.window is None or repeat:
            progress = Progress(StderrReporter())
            try:
                result = work(progress)
            except Cancelled:
                self.report({"WARNING"}, f"{title}: cancelled")
                return {"CANCELLED"}
            except Exception as error:  # reported, not raised: Blender keeps running
                report_error(self, title, error)
                return {"CANCELLED"}
            return self.finish(context, result)

        self._progress = Progress()
        self._outcome = None

        def run():
            try:
                self._outcome = ("ok", work(self._progress))
            except Cancelled:
                self._outcome = ("cancelled", None)
            except Exception as error:
                self._outcome = ("error", error)

        self._thread = threading.Thread(target=run, name=f"uw: {title}", daemon=True)
        self._thread.start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 100)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC" and event.value == "PRESS":
            self._progress.cancel()
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        percent = int(self._progress.fraction * 100)
        context.window_manager.progress_update(percent)
        context.workspace.status_text_set(
            f"{self._title}: {percent}%  {self._progress.message}   (Esc to cancel)")
        if self._thread.is_alive():
            return {"RUNNING_MODAL"}
        self._end(context)
        status, value = self._outcome
        if status == "cancelled":
            self.report({"WARNING"}, f"{self._title}: cancelled")
            return {"CANCELLED"}
        if status == "error":
            report_error(self, self._title, value)
            return {"CANCELLED"}
        return self.finish(context, value)

    def cancel(self, context):
        if self._progress is not None:
            self._progress.cancel()
        if self._thread is not None:
            self._thread.join(timeout=15)  # the child is terminated at once; this is its clean-up
        self._end(context)

    def _end(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        context.workspace.status_text_set(None)

    def finish(self, context, result):  # pragma: no cover - overridden
        return {"FINISHED"}
