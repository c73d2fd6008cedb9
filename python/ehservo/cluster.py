"""Where ehservo's many-run jobs run: Dask distributed.

A ``LocalCluster`` of worker processes by default (one thread each: the C++
simulator releases the GIL, but a process per core keeps the workers apart),
or a running scheduler by address (``tcp://host:8786``). The same code runs
on either; the tasks are plain functions of this package, importable on
every worker.
"""

from __future__ import annotations

import contextlib
from typing import Iterator, Optional


class ClusterError(RuntimeError):
    """The cluster cannot be used: the message says which and why."""


@contextlib.contextmanager
def dask_client(workers: Optional[int] = None, scheduler: Optional[str] = None,
                timeout_s: float = 5.0) -> Iterator["distributed.Client"]:  # noqa: F821
    """A Dask client: to `scheduler` if given, else to a LocalCluster of `workers` processes."""
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=f"{timeout_s}s")
        except (OSError, TimeoutError) as exc:
            raise ClusterError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        with client:
            yield client
        return
    if workers is None or workers < 1:
        raise ClusterError(f"workers must be >= 1, got {workers}")
    # The scheduler's HTTP server on a free port: two clusters on one machine (a test beside a tuning run)
    # must not meet at 8787.
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        yield client
