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

from twip_hil.campaign.engine import run_batch
from twip_hil.campaign.store import INSTALL_HINT
from twip_hil.host.lifeline import die_with_parent

Batch = list[dict[str, Any]]
CONNECT_TIMEOUT_S = 5.0


class ExecutorError(ValueError):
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
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


@contextmanager
def executor(workers: int | None, scheduler: str | None) -> Iterator[Executor]:
    """The executor for ``--workers`` and ``--scheduler`` (the scheduler wins)."""
    if workers is not None and workers < 1:
        raise ExecutorError(f"--workers must be at least 1, got {workers}")
    if scheduler is not None:
        with _dask_client(scheduler) as client:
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
            pool.shutdown(wait=False, cancel_futures=True)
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


@contextmanager
def _dask_client(address: str) -> Iterator[Any]:
    try:
        from distributed import Client
    except ImportError:
        raise ExecutorError(f"--scheduler needs dask.distributed: {INSTALL_HINT}") from None
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ExecutorError(
            f"--scheduler {address}: no Dask scheduler answered within "
            f"{CONNECT_TIMEOUT_S:g} s ({reason})"
        ) from None
    try:
        if not client.scheduler_info()["workers"]:
            client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
    except TimeoutError:
        client.close()
        raise ExecutorError(f"--scheduler {address}: the scheduler has no workers") from None
    try:
        yield client
    finally:
        client.close()
