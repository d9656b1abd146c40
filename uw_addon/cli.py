"""The one command line: ``python -m uw_addon <stage> ...``.

Each stage lives in ``uw_addon/commands/<stage>.py`` and exposes ``HELP`` (one
line), ``configure(parser)`` and ``run(args, progress) -> dict``.
``run`` returns the figures printed as the last stdout line under ``--json``; it
raises :class:`CommandError` for a failure the user can act on. A module may also
expose ``terminal_summary(result) -> str``: printed on stderr at the end when stderr
is a terminal (stdout keeps the JSON alone). A non-empty
``failed`` list in the result makes the exit status 1 (the batch went on).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import json
import os
import signal
import sys
import threading
import time
import traceback

from . import __version__, deps, log
from .pipeline.stages import STAGES as PIPELINE_STAGES
from .progress import Cancelled, Progress, StderrReporter

# (sub-command, module under commands/): the pipeline's stages that have a command, in pipeline
# order (pipeline/stages.py), then the commands on a .blend or a model, the whole chain, the tools.
COMMANDS = tuple((stage.command, stage.command) for stage in PIPELINE_STAGES if stage.command) + (
    ("import", "import_model"),
    ("trim", "trim"),
    ("recolour", "recolour"),
    ("pipeline", "pipeline"),
)
TOOLS = (
    ("eval-features", "eval_features"),
)

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_CANCELLED = 0, 1, 2, 130


class CommandError(Exception):
    """A failure with a message for the user (names the file and the problem)."""


def _command_module(module_name: str):
    return importlib.import_module(f"{__package__}.commands.{module_name}")


def build_parser(prog: str = "python -m uw_addon") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Underwater photogrammetry: dive photos to an exhibition-ready 3D model. "
                    f"The pipeline's stages, in order: {', '.join(stage.name for stage in PIPELINE_STAGES)} "
                    "('pipeline' runs them all; the blender stage imports, recolours and exports, as the "
                    "import, trim and recolour commands do on a .blend).",
    )
    parser.add_argument("--version", action="version", version=f"uw_addon {__version__}")
    sub = parser.add_subparsers(dest="stage", metavar="STAGE")
    for name, module_name in COMMANDS + TOOLS:
        module = _command_module(module_name)
        help_text = getattr(module, "HELP", "")
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--json", action="store_true",
                       help="print one JSON object with the figures as the last line of stdout")
        p.add_argument("--progress-lines", action="store_true",
                       help="progress as machine-readable 'PROGRESS <fraction> <message>' lines on stderr")
        loudness = p.add_mutually_exclusive_group()
        loudness.add_argument("--quiet", action="store_true",
                              help="errors only on stderr: no progress, no warnings, COLMAP's errors only")
        loudness.add_argument("--verbose", action="store_true",
                              help="also the project's info messages and COLMAP's own INFO log on stderr")
        module.configure(p)
        p.set_defaults(_module=module)
    return parser


def _install_cancel_on_signals(progress: Progress, reported: threading.Event):
    """SIGTERM (a parent cancelling) and Ctrl-C become a cooperative cancel. A second
    one stops at once with KeyboardInterrupt, which :func:`main` reports as a cancel
    (the stages' ``finally`` blocks still remove their temporary files). Once the stage
    is over (``reported`` set) they change nothing: its outcome is being printed."""
    def handler(signum, frame):
        if reported.is_set():
            return
        if progress.cancelled:  # second signal: stop now
            raise KeyboardInterrupt
        progress.cancel()
    previous = {}
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            previous[sig] = signal.signal(sig, handler)
        except (ValueError, OSError):  # not the main thread
            pass
    return previous


def main(argv=None, prog: str = "python -m uw_addon") -> int:
    """Run one stage with ``argv`` (default: this process's arguments); its exit status.
    ``prog``: how the usage lines name the command (Blender's ``--command`` form has its own)."""
    try:
        return _main(argv, prog)
    except KeyboardInterrupt:  # Ctrl-C before the stage's own handling (while importing)
        print("uw_addon: cancelled", file=sys.stderr)
        return EXIT_CANCELLED


def _main(argv, prog) -> int:
    deps.cv2()  # before anything can load pycolmap (see deps.py)

    parser = build_parser(prog)
    args = parser.parse_args(argv)
    if not args.stage:
        parser.print_help()
        return EXIT_USAGE
    module = args._module

    def emit(result: dict):
        if args.json:
            print(json.dumps(result, default=_json_default), flush=True)

    # On a terminal, a bar redrawn in place (the log's lines go above it); else plain lines.
    on_terminal = sys.stderr.isatty() and os.environ.get("TERM") != "dumb"
    reporter = None if args.quiet else StderrReporter(machine=args.progress_lines, tty=on_terminal,
                                                      stage=args.stage)
    above_bar = reporter.above_bar() if reporter is not None and reporter.tty else None
    log.configure(log.QUIET if args.quiet else log.VERBOSE if args.verbose else log.NORMAL, args.stage,
                  stream=above_bar)
    progress = Progress(reporter, on_stage=reporter.set_stage if reporter is not None else None)
    reported = threading.Event()
    previous = _install_cancel_on_signals(progress, reported)
    started = time.perf_counter()
    finished = False
    stderr = sys.stderr
    try:
        try:
            if above_bar is not None:  # a command's own lines on stderr go above the bar too
                sys.stderr = above_bar
            result = module.run(args, progress) or {}
        finally:
            sys.stderr = stderr
            if reporter is not None:
                reporter.close()
        code = EXIT_FAILED if result.get("failed") else EXIT_OK
        finished = True
    except (Cancelled, KeyboardInterrupt):
        print(f"uw_addon {args.stage}: cancelled; nothing half-written was left behind.", file=sys.stderr)
        result, code = {"cancelled": True}, EXIT_CANCELLED
    except CommandError as error:
        print(f"uw_addon {args.stage}: error: {error}", file=sys.stderr)
        result, code = {"error": str(error)}, EXIT_FAILED
    except OSError as error:  # disk full, read-only, no permission: the file and what to do
        if os.environ.get("UW_DEBUG") or args.verbose:
            traceback.print_exc()
        message = os_error_message(error)
        print(f"uw_addon {args.stage}: error: {message}", file=sys.stderr)
        result, code = {"error": message}, EXIT_FAILED
    except Exception as error:  # the core's own errors name the file; no traceback for users
        if os.environ.get("UW_DEBUG") or args.verbose:
            traceback.print_exc()
        message = str(error) or type(error).__name__
        print(f"uw_addon {args.stage}: error: {message} (--verbose or UW_DEBUG=1 for the traceback)", file=sys.stderr)
        result, code = {"error": message}, EXIT_FAILED
    finally:
        reported.set()
    result.setdefault("stage", args.stage)
    result.setdefault("seconds", round(time.perf_counter() - started, 3))
    if finished and reporter is not None and reporter.tty and hasattr(module, "terminal_summary"):
        try:
            summary = module.terminal_summary(result)
        except Exception as error:  # noqa: BLE001 - the run is done; its summary is only a view of it
            summary = f"uw_addon {args.stage}: no summary ({error}); the figures are in the JSON"
        if summary:
            print(summary, file=sys.stderr, flush=True)
    emit(result)
    for sig, handler in previous.items():
        signal.signal(sig, handler)
    return code


_OS_ADVICE = {errno.ENOSPC: "the disk is full: free some room and run again (a re-run resumes)",
              errno.EDQUOT: "the disk quota is used up: free some room and run again (a re-run resumes)",
              errno.EROFS: "the file system is read-only: choose another output folder",
              errno.EACCES: "no permission to write there: choose another output folder"}


def os_error_message(error: OSError) -> str:
    """``PATH: what went wrong; what to do`` for an error of the operating system."""
    where = f"{error.filename}: " if error.filename else ""
    advice = _OS_ADVICE.get(error.errno)
    return f"{where}{error.strerror or error}" + (f"; {advice}" if advice else "")


def exit_quietly(code: int):
    """End the process with ``code``. The outcome is printed: a late Ctrl-C or SIGTERM
    must neither print a traceback nor, arriving while the interpreter shuts down
    (Python's handlers reset to the default), kill it with another exit status."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError, OSError):
            signal.signal(sig, signal.SIG_IGN)
    sys.exit(code)


def _json_default(value):
    # numpy scalars and arrays, paths
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


def blender_argv(argv):
    """The arguments meant for us when running inside Blender (after ``--``)."""
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    return []
