"""What tests import: the repository's paths, the CLI run in a child process, the extension
loaded as Blender loads it. (Fixtures are in conftest.py.)"""

import contextlib
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATASETS = ROOT.parent / "shared" / "datasets"
EXTENSION_PACKAGE = "uw_photogrammetry"


def python_env(**extra) -> dict:
    """This process's environment for a child Python, with this repository first on its path
    (the child imports the same ``uw_addon`` and ``tests`` as the tests do)."""
    env = dict(os.environ, **extra)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    return env


def run_cli(*args, timeout=600, env=None, cwd=None):
    """Run ``python -m uw_addon ARGS`` in a child process; return CompletedProcess."""
    full_env = python_env()
    if env:
        full_env.update(env)
    return subprocess.run([sys.executable, "-m", "uw_addon", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, env=full_env,
                          cwd=cwd or ROOT)


def last_json(stdout: str) -> dict:
    import json
    lines = [line for line in stdout.strip().splitlines() if line.startswith("{")]
    assert lines, f"no JSON line in stdout: {stdout!r}"
    return json.loads(lines[-1])


def load_extension():
    """Import the repository root as Blender would import the extension, and register it."""
    if EXTENSION_PACKAGE in sys.modules:
        return sys.modules[EXTENSION_PACKAGE]
    spec = importlib.util.spec_from_file_location(
        EXTENSION_PACKAGE, ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[EXTENSION_PACKAGE] = module
    spec.loader.exec_module(module)
    module.register()
    return module


def interrupt_cli(*args, when: str, delay=0.0, signals=("SIGINT",), to_group=True, gap=0.2, deadline=2.0,
                  wait=600):
    """Run ``python -m uw_addon ARGS`` in a session of its own, wait for a stderr line
    containing ``when`` and ``delay`` seconds more, then send ``signals`` (names, ``gap``
    seconds apart): to the
    whole process group as a terminal's Ctrl-C does, or (``to_group=False``) to the
    process alone as the panel's cancel does. Returns ``(returncode, stdout, stderr,
    seconds from the first signal to the exit, pids left in the group)``; whatever still
    runs ``deadline`` seconds after the last signal is killed (returncode -9)."""
    import signal
    import threading
    import time
    from types import SimpleNamespace

    full_env = python_env()
    child = subprocess.Popen([sys.executable, "-m", "uw_addon", *map(str, args)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=full_env, cwd=ROOT, start_new_session=True)
    lines, stdout, seen = [], [], threading.Event()

    def read_stderr():
        for line in child.stderr:
            lines.append(line)
            if when in line:
                seen.set()
        seen.set()

    readers = [threading.Thread(target=read_stderr),
               threading.Thread(target=lambda: stdout.append(child.stdout.read()))]
    for reader in readers:
        reader.start()
    try:
        seen.wait(wait)
        time.sleep(delay)
        assert child.poll() is None, f"ended before {when!r} was seen: {''.join(lines)[-2000:]}"
        sent = time.monotonic()
        for i, name in enumerate(signals):
            time.sleep(gap if i else 0)
            with contextlib.suppress(ProcessLookupError):  # already gone after the first
                (os.killpg if to_group else os.kill)(child.pid, getattr(signal, name))
        try:
            child.wait(deadline)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
        seconds = time.monotonic() - sent - gap * (len(signals) - 1)
        time.sleep(0.2)  # a child process of the CLI that outlives it, had it no reason to exit
        left = _group_members(child.pid)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.pid, signal.SIGKILL)
        for reader in readers:
            reader.join(30)
    return SimpleNamespace(returncode=child.returncode, stdout="".join(stdout), stderr="".join(lines),
                           seconds=seconds, left=left)


def _group_members(pgid):
    """The live processes (not zombies) still in process group ``pgid`` (Linux /proc)."""
    members = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                # /proc/PID/stat: "pid (comm) state ppid pgrp ..."; comm may hold spaces
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                if int(fields[2]) == pgid and fields[0] != "Z":
                    members.append(int(entry.name))
    return members


def run_cli_on_terminal(*args, columns=100, timeout=600):
    """Run ``python -m uw_addon ARGS`` with stderr on a real pseudo-terminal ``columns``
    wide (stdout a pipe, as ``--json | jq`` has it); return ``(returncode, stdout, what
    the terminal received)``, the terminal's bytes as text (newlines as the pty sends
    them: ``\\r\\n``)."""
    import fcntl
    import struct
    import termios
    import threading

    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))
    full_env = python_env(TERM="xterm")
    full_env.pop("COLUMNS", None)
    try:
        child = subprocess.Popen([sys.executable, "-m", "uw_addon", *map(str, args)], stdout=subprocess.PIPE,
                                 stderr=slave, stdin=subprocess.DEVNULL, env=full_env, cwd=ROOT)
    finally:
        os.close(slave)
    received = []

    def read_terminal():
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: every process holding the terminal's other end has closed it
                return
            if not data:
                return
            received.append(data)

    reader = threading.Thread(target=read_terminal, daemon=True)
    reader.start()
    try:
        stdout, _ = child.communicate(timeout=timeout)
    finally:
        if child.poll() is None:
            child.kill()
        reader.join(10)
        os.close(master)
    return child.returncode, stdout.decode(), b"".join(received).decode(errors="replace")
