"""Where the per-photo tasks run: this machine's process pool, or a Dask cluster.

:func:`task_executor` is the one seam: a stage submits its tasks to the
``concurrent.futures.Executor`` it returns and collects their results as they finish,
whatever runs them. By default that is :class:`~uw_addon.processes.WorkerPool`; with a
scheduler's address (``[cluster] address``, ``--cluster``) it is Dask ``distributed``'s own
executor on that cluster (``Client.get_executor``), and Dask is imported only then, so the
Blender extension never needs it. Dask re-runs the task of a worker that is lost on another
worker; the tasks write their outputs atomically, so a re-run leaves the same files.
The workers must see the photos and the output folder at the same paths (a shared file
system) and import this ``uw_addon``.
"""

from __future__ import annotations

import concurrent.futures
from dataclasses import dataclass

from .log import get_logger
from .options import option
from .processes import WorkerPool

logger = get_logger(__name__)

# Seconds to wait for a scheduler to answer before saying it cannot be reached.
CONNECT_TIMEOUT = 10


class ClusterError(Exception):
    """The named cluster cannot be used; the message names its address and what to do."""


@dataclass
class ClusterOptions:
    """Where the per-photo work of the dense stage runs."""

    address: str | None = option(None, "a Dask scheduler (tcp://HOST:8786) to run the depth maps on, its "
                                       "workers seeing the output folder at the same path (unset: this "
                                       "machine's worker processes)", flag="--cluster", metavar="ADDRESS")


# why: docs/decisions/cluster-dask.md
def task_executor(jobs: int, address: str | None = None, initializer=None, initargs=()):
    """An executor for per-photo tasks: a :class:`WorkerPool` of ``jobs`` processes, or with
    ``address`` the workers of the Dask scheduler there (``jobs`` is then theirs to decide).

    ``initializer(*initargs)`` runs once in every worker process, on a cluster also in the
    workers that join later (``initargs`` must then pickle). Raises :class:`ClusterError`
    before any task when the scheduler cannot be reached or Dask is not installed.
    ``shutdown(cancel_futures=True)`` drops the tasks not finished: the pool's are cancelled,
    the cluster's released (a task already running on a worker ends there unheard).
    """
    if address is None:
        return WorkerPool(jobs, initializer=initializer, initargs=initargs)
    return _ClusterExecutor(connect(address), initializer, initargs)


def connect(address: str):
    """A ``distributed.Client`` of the scheduler at ``address``; :class:`ClusterError` naming the
    address when Dask is missing or the scheduler does not answer within ``CONNECT_TIMEOUT``."""
    try:
        import distributed  # lazy: an optional dependency, only when a cluster is named
    except ImportError:
        raise ClusterError(f"cluster {address}: Dask is not installed (pip install -r requirements.txt "
                           "installs dask and distributed); leave the cluster address unset to use this "
                           "machine's processes") from None
    try:
        client = distributed.Client(address, timeout=CONNECT_TIMEOUT, set_as_default=False)
    except (OSError, ValueError, TypeError) as error:  # refused, timed out, or no such address
        # Dask retries a refused connection until the timeout, and its message repeats the address.
        reason = f"no answer within {CONNECT_TIMEOUT} s" if isinstance(error, OSError) else str(error)
        raise ClusterError(f"cannot reach the Dask scheduler at {address} ({reason}): start one there with "
                           f"`dask scheduler` and its workers with `dask worker {address}`, or leave the "
                           "cluster address unset to use this machine's processes") from None
    if not client.scheduler_info().get("workers"):
        logger.warning(f"the Dask scheduler at {address} has no workers yet: the tasks wait for one "
                       f"(`dask worker {address}`)")
    return client


def check_cluster(address: str | None) -> None:
    """:class:`ClusterError` now, before any work, if ``address`` names a scheduler that cannot be
    reached (None: this machine, nothing to check)."""
    if address is not None:
        connect(address).close()


class _ClusterExecutor(concurrent.futures.Executor):
    """Dask's executor on ``client``, closing the client with it and taking the pool's
    ``cancel_futures``. Tasks are submitted impure: each is work to do, not a value to share."""

    def __init__(self, client, initializer, initargs):
        self.client = client
        self.start = (initializer, tuple(initargs))
        self.executor = client.get_executor(pure=False)

    def submit(self, fn, /, *args, **kwargs):
        return self.executor.submit(_in_started_worker, *self.start, fn, *args, **kwargs)

    def shutdown(self, wait=True, *, cancel_futures=False):
        try:
            self.executor.shutdown(wait=wait and not cancel_futures)  # wait=False releases the tasks
        finally:
            self.client.close()


_STARTED = set()  # the initializers this worker process has run


def _in_started_worker(initializer, initargs, fn, *args, **kwargs):
    """On a Dask worker: ``initializer(*initargs)`` once per process (as the pool's workers run it
    as they start), then the task."""
    if initializer is not None:
        key = (initializer.__module__, initializer.__qualname__)
        if key not in _STARTED:
            initializer(*initargs)
            _STARTED.add(key)
    return fn(*args, **kwargs)
