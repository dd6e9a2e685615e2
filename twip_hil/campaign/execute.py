"""Where batches run: this process, a pool of processes on every core, or a Dask cluster.

Each executor takes a list of batches and yields (batch, outcomes) as batches finish, in
whatever order they finish. A Dask cluster needs twip-hil installed on its workers (the
tasks are ``engine.run_batch`` by reference); one thread per worker process suits them, since
a batch keeps one core busy in numpy.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from typing import Any, Protocol

from twip_hil.campaign import scheduler as dask_scheduler
from twip_hil.campaign.engine import run_batch
from twip_hil.errors import UsageError
from twip_hil.host.lifeline import die_with_parent

Batch = list[dict[str, Any]]
WORKERS_PER_CORE = 4
"""The most local workers per core: one per core is the default and the fastest (a batch keeps
a core busy in numpy); more only share the cores, and thousands would fork thousands of
processes."""


class ExecutorError(UsageError):
    """The executor cannot be had (bad worker count, a scheduler that does not answer)."""


class Executor(Protocol):
    workers: int

    def map(self, batches: list[Batch]) -> Iterator[tuple[Batch, dict[str, list[Any]]]]: ...


class InProcess:
    """One worker: this process (no pool to start, nothing to pickle)."""

    workers = 1

    def map(self, batches: list[Batch]) -> Iterator[tuple[Batch, dict[str, list[Any]]]]:
        for batch in batches:
            yield batch, run_batch(batch)


class LocalPool:
    """``workers`` processes on this machine, fed one batch each at a time: nothing waits in
    the pool's queue, so an interrupt ends with the batches running."""

    def __init__(self, pool: ProcessPoolExecutor, workers: int) -> None:
        self._pool = pool
        self.workers = workers

    def map(self, batches: list[Batch]) -> Iterator[tuple[Batch, dict[str, list[Any]]]]:
        waiting = iter(batches)
        pending: dict[Future, Batch] = {}

        def submit_next() -> None:
            batch = next(waiting, None)
            if batch is not None:
                pending[self._pool.submit(run_batch, batch)] = batch

        for _ in range(self.workers):
            submit_next()
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    batch = pending.pop(future)
                    submit_next()
                    yield batch, future.result()
        finally:
            for future in pending:
                future.cancel()


class DaskCluster:
    """The workers of a running Dask scheduler."""

    def __init__(self, client: Any) -> None:
        self._client = client
        workers = client.scheduler_info()["workers"].values()
        self.workers = sum(w.get("nthreads", 1) for w in workers)

    def map(self, batches: list[Batch]) -> Iterator[tuple[Batch, dict[str, list[Any]]]]:
        from distributed import as_completed

        futures = {self._client.submit(run_batch, b, pure=False): b for b in batches}
        try:
            with self._client.as_current():  # as_completed looks for the current client
                for future in as_completed(list(futures)):
                    yield futures[future], future.result()
        finally:
            self._client.cancel(list(futures))


def cpu_count() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def check(workers: int | None, scheduler: str | None) -> str | None:
    """ExecutorError (or SchedulerError) for a worker count out of 1..WORKERS_PER_CORE per
    core or a malformed scheduler address; the address normalized, before anything starts."""
    most = WORKERS_PER_CORE * cpu_count()
    if workers is not None and not 1 <= workers <= most:
        raise ExecutorError(
            f"--workers must be within 1..{most} ({WORKERS_PER_CORE} per core of the "
            f"{cpu_count()} this process may run on), got {workers}"
        )
    return None if scheduler is None else dask_scheduler.normalize(scheduler)


@contextmanager
def executor(workers: int | None, scheduler: str | None) -> Iterator[Executor]:
    """The executor for ``--workers`` and ``--scheduler`` (the scheduler wins)."""
    address = check(workers, scheduler)
    if address is not None:
        with dask_scheduler.client(address) as client:
            yield DaskCluster(client)
        return
    count = workers if workers is not None else cpu_count()
    if count == 1:
        yield InProcess()
        return
    # Forked or spawned, a worker is this process's child; started by a fork server (the
    # default from Python 3.14 on Linux), the server's, which ends with this process.
    parent = None if multiprocessing.get_start_method() == "forkserver" else os.getpid()
    with ProcessPoolExecutor(
        max_workers=count, initializer=_start_worker, initargs=(parent,)
    ) as pool:
        try:
            yield LocalPool(pool, count)
        except BaseException:
            # Interrupted or failed: end the running batches now rather than wait for them.
            # (The executor has no public way to stop its workers before Python 3.14.)
            for process in list(getattr(pool, "_processes", {}).values()):
                process.terminate()
            # Wait for the executor's manager thread (the workers are ended, so it ends at
            # once): left running, it races the interpreter's exit, which wakes it through a
            # pipe the thread may be closing ("Exception ignored ... Bad file descriptor").
            pool.shutdown(wait=True, cancel_futures=True)
            raise


def _start_worker(parent_pid: int | None) -> None:
    """A pool worker ends with the sweep's process, even a SIGKILLed one, and leaves the
    stop signals to it: a Ctrl-C or a hang-up reaches the whole process group, and the sweep
    then ends its workers itself (SIGTERM), keeping what finished; a worker that raised the
    KeyboardInterrupt it inherited from the sweep would print a traceback."""
    die_with_parent(parent_pid)
    for signum in (signal.SIGINT, signal.SIGHUP):
        signal.signal(signum, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
