"""Independent jobs over one decoded log, run on the machine's other cores.

``replay --verify`` decodes each drive line and the IMU stream again: jobs that share only the
log read before them. Forked children inherit that log without copying or re-reading it, and
send back a pickled result; the parent runs its own share meanwhile. Where fork is not safe or
not worth it (not Linux, one core, threads running that a fork would leave behind holding
their locks) every job runs here, in order, with the same results.
"""

from __future__ import annotations

import os
import pickle
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Outcome:
    """A job's return value, or the exception it raised."""

    value: Any = None
    error: BaseException | None = None

    def get(self) -> Any:
        """The value; the job's exception raised again, here."""
        if self.error is not None:
            raise self.error
        return self.value


def _attempt(job: Callable[[], Any]) -> Outcome:
    try:
        return Outcome(value=job())
    except Exception as exc:
        return Outcome(error=exc)


def usable_cores() -> int:
    """The cores this process may run on: 1 where forking is not safe here."""
    if sys.platform != "linux" or threading.active_count() > 1:
        return 1
    return len(os.sched_getaffinity(0))


def run_jobs(jobs: Sequence[Callable[[], Any]], costs: Sequence[float]) -> list[Outcome]:
    """Each job's ``Outcome``, in the order given; ``costs`` (any unit) balance the shares.

    Jobs are split into as many shares as there are usable cores, the costliest first onto
    the lightest share; every share but the first runs in a forked child. A child that dies
    or sends nothing readable has its jobs run again here: the result never depends on how
    the work was split.
    """
    shares: list[list[int]] = [[] for _ in range(min(len(jobs), usable_cores()))]
    loads = [0.0] * len(shares)
    for i in sorted(range(len(jobs)), key=lambda i: -costs[i]):
        lightest = loads.index(min(loads))
        shares[lightest].append(i)
        loads[lightest] += costs[i]
    children = [_fork(jobs, share) for share in shares[1:] if share]
    outcomes: dict[int, Outcome] = {i: _attempt(jobs[i]) for i in shares[0]} if shares else {}
    for pid, reader, share in children:
        received = _collect(pid, reader)
        for i in share:
            outcomes[i] = received[i] if received and i in received else _attempt(jobs[i])
    return [outcomes[i] for i in range(len(jobs))]


def _fork(jobs: Sequence[Callable[[], Any]], share: list[int]) -> tuple[int, int, list[int]]:
    reader, writer = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: its share, pickled to the pipe, and out without cleanup
        status = 1
        try:
            os.close(reader)
            results = {i: _attempt(jobs[i]) for i in share}
            try:
                data = pickle.dumps(results, pickle.HIGHEST_PROTOCOL)
            except Exception:  # an unpicklable value or exception: the parent runs them
                data = b""
            with os.fdopen(writer, "wb") as pipe:
                pipe.write(data)
            status = 0
        finally:
            os._exit(status)
    os.close(writer)
    return pid, reader, share


def _collect(pid: int, reader: int) -> dict[int, Outcome] | None:
    """A child's outcomes (None if it sent none that unpickle), the child reaped."""
    with os.fdopen(reader, "rb") as pipe:
        data = pipe.read()
    os.waitpid(pid, 0)
    try:
        return pickle.loads(data) if data else None
    except Exception:
        return None
