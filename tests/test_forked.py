"""forked.run_jobs: the same outcomes, in order, however the jobs are split; a dead child's
jobs run again here; no fork while other threads run."""

import os
import signal
import threading

import pytest

from twip_hil.record import forked

PARENT = os.getpid()


class Refused(Exception):
    pass


def refuse() -> None:
    raise Refused("no")


@pytest.fixture
def three_cores(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2})


def test_outcomes_come_in_order_with_their_exceptions(three_cores):
    jobs = [lambda: 1, os.getpid, refuse, lambda: [2, 3], os.getpid]
    outcomes = forked.run_jobs(jobs, [1, 5, 1, 1, 4])
    assert outcomes[0].get() == 1 and outcomes[3].get() == [2, 3]
    with pytest.raises(Refused, match="no"):
        outcomes[2].get()
    pids = {outcomes[1].get(), outcomes[4].get()}
    assert len(pids) == 2 and PARENT in pids  # the two costliest on different shares


def test_a_child_that_dies_has_its_jobs_run_here(three_cores):
    def die_unless_here() -> int:
        if os.getpid() != PARENT:
            os.kill(os.getpid(), signal.SIGKILL)
        return os.getpid()

    outcomes = forked.run_jobs([os.getpid, die_unless_here], [2, 1])
    assert [o.get() for o in outcomes] == [PARENT, PARENT]


def test_an_unpicklable_result_is_computed_here(three_cores):
    outcomes = forked.run_jobs([os.getpid, lambda: (os.getpid(), threading.Lock())], [2, 1])
    assert outcomes[1].get()[0] == PARENT


def test_nothing_forks_while_another_thread_runs(three_cores):
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        assert forked.usable_cores() == 1
        outcomes = forked.run_jobs([os.getpid] * 3, [1, 1, 1])
    finally:
        stop.set()
        other.join()
    assert [o.get() for o in outcomes] == [PARENT] * 3
