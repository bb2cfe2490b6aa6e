"""One executor layer for batch work: a local process pool, a Dask cluster, or this process.

Everything here is a ``concurrent.futures.Executor``, so the callers (``replay-batch``,
``hil sweep``, ``hil compare``) submit the same pure, top-level work function whatever runs it,
and collect the results in input order: the results are bit-identical whatever the executor and
the worker count.

- ``scheduler=None``: a ``ProcessPoolExecutor`` of ``workers`` processes started by
  ``forkserver`` (``spawn`` where there is none): a worker never inherits the caller's threads,
  locks or open buses, which ``fork`` would copy. ``workers=0``: this process, no pool.
- ``scheduler="local"``: a Dask ``LocalCluster`` (worker processes, one thread each) on this
  machine.
- ``scheduler="tcp://HOST:PORT"``: an existing Dask scheduler (``dask scheduler`` on one machine,
  ``dask worker tcp://HOST:PORT`` on each machine that works).

With Dask, a task whose worker dies (killed, out of memory, machine lost) is rescheduled by the
scheduler on another worker; ``retries`` also retries a task that raised. Dask is the ``[fleet]``
extra and is imported only when a scheduler is asked for.
"""
from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from typing import Any, Callable

LOCAL_SCHEDULER = "local"


class SchedulerAddressError(ValueError):
    """A ``--scheduler`` value that is neither ``local`` nor a ``tcp://HOST:PORT`` address."""


class InProcessExecutor(Executor):
    """Runs each task at once in this process: the reference for the others, and the baseline of
    the scheduler-overhead measurement."""

    def submit(self, fn: Callable, /, *args: Any, **kwargs: Any) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(exc)
        return future


class DaskExecutor(Executor):
    """A Dask client's executor that also closes the client (and the cluster it started)."""

    def __init__(self, client, cluster=None, *, retries: int = 0):
        self.client = client
        self._cluster = cluster
        # pure=False: two tasks with equal arguments are two runs, never one cached result
        self._executor = client.get_executor(retries=retries, pure=False)

    def submit(self, fn: Callable, /, *args: Any, **kwargs: Any) -> Future:
        return self._executor.submit(fn, *args, **kwargs)

    def map(self, fn: Callable, *iterables, timeout=None, chunksize=1):
        return self._executor.map(fn, *iterables, timeout=timeout)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        try:
            self._executor.shutdown(wait=wait)
        finally:
            self.client.close()
            if self._cluster is not None:
                self._cluster.close()


def default_workers() -> int:
    return max(1, os.cpu_count() or 1)


def check_scheduler(scheduler: str | None) -> str | None:
    if scheduler is None or scheduler == LOCAL_SCHEDULER:
        return scheduler
    if "://" not in scheduler:
        raise SchedulerAddressError(
            f"--scheduler {scheduler!r}: give 'local' or the address of a Dask scheduler, "
            "e.g. tcp://HOST:8786")
    return scheduler


def process_context():
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")


def add_scheduler_arguments(parser, *, retries_default: int = 2) -> None:
    """``--scheduler`` and ``--retries``, the same on every batch command (as python-can's
    ``can.cli.add_bus_arguments`` gives every tool the same bus arguments)."""
    parser.add_argument("--scheduler", default=None,
                        help="'local' (a Dask LocalCluster) or tcp://HOST:PORT (a Dask scheduler); "
                             "default: a local process pool")
    parser.add_argument("--retries", type=int, default=retries_default,
                        help="Dask: retries of a task that raised (a lost worker's task is "
                             f"rescheduled anyway); default {retries_default}")


def make_executor(workers: int | None = None, scheduler: str | None = None, *,
                  retries: int = 0) -> Executor:
    """The executor for ``workers`` and ``scheduler`` (see the module text). Raises ImportError
    (name ``distributed``) when a scheduler is asked for without the [fleet] extra, and
    SchedulerAddressError for a malformed address."""
    scheduler = check_scheduler(scheduler)
    if scheduler is None:
        if workers == 0:
            return InProcessExecutor()
        return ProcessPoolExecutor(max_workers=workers or default_workers(),
                                   mp_context=process_context())
    from distributed import Client, LocalCluster  # noqa: PLC0415 - the [fleet] extra

    if scheduler == LOCAL_SCHEDULER:
        # worker processes with one thread each: the work is pure Python (the GIL), and one
        # process per task is what a remote worker does too
        cluster = LocalCluster(processes=True, n_workers=workers or default_workers(),
                               threads_per_worker=1, dashboard_address=None)
        return DaskExecutor(Client(cluster), cluster, retries=retries)
    return DaskExecutor(Client(scheduler), retries=retries)


def run_ordered(executor: Executor, fn: Callable, items, *, on_done: Callable | None = None) -> list:
    """``fn(item)`` for every item on ``executor``; the results in the order of ``items``.
    ``on_done(index, result)`` is called as each one finishes (in completion order), e.g. to
    record it or show progress. An exception of a task is raised here."""
    from concurrent.futures import as_completed  # noqa: PLC0415

    items = list(items)
    futures = {executor.submit(fn, item): i for i, item in enumerate(items)}
    results: list = [None] * len(items)
    for future in as_completed(futures):
        index = futures[future]
        results[index] = future.result()
        if on_done is not None:
            on_done(index, results[index])
    return results
