"""A real Dask cluster on this machine for the tests and the bench: ``dask scheduler`` and
single-thread ``dask worker`` processes, started from this Python's bin folder, importing this
repository's ``uw_addon``."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DASK = Path(sys.executable).with_name("dask")


def free_port() -> int:
    """A TCP port of 127.0.0.1 that nothing listens on (as of now)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@contextlib.contextmanager
def local_cluster(workers: int, scratch: Path):
    """Yield the address of a scheduler with ``workers`` workers of one thread, each its own
    ``dask worker`` process (its nanny starts a killed worker again); their logs go to
    ``scratch/cluster.log``. All are stopped on exit, the workers first."""
    import distributed

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    scratch.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    with open(scratch / "cluster.log", "wb") as logs:
        def start(*args):
            return subprocess.Popen([str(DASK), *args], cwd=ROOT, env=env, stdout=logs, stderr=logs)

        processes = [start("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard")]
        try:
            for i in range(workers):
                processes.append(start("worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                                       "--local-directory", str(scratch / f"worker{i}")))
            with distributed.Client(address, timeout=60, set_as_default=False) as client:
                client.wait_for_workers(workers, timeout=120)
            yield address
        finally:
            for process in reversed(processes):
                process.terminate()
            for process in reversed(processes):
                try:
                    process.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
