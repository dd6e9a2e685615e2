"""Real-time hygiene for the loop's thread: timer slack, garbage collection, and the opt-in
``[loop] realtime`` requests (SCHED_FIFO, mlockall, CPU affinity).

Each request is a wish, not a requirement: where the system refuses (no privilege, no such
call on this platform) the run goes on with normal scheduling and says so in one line.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import sys
from collections.abc import Callable, Iterator

FIFO_PRIORITY = 50  # above every normal thread, below the kernel's own real-time threads
DEVICES_FIFO_PRIORITY = FIFO_PRIORITY - 1  # the emulated devices: above normal, below the loop
MCL_CURRENT, MCL_FUTURE = 1, 2
PR_SET_TIMERSLACK = 29
TIMER_SLACK_NS = 1000
OVERDUE_FACTOR = 10


def cut_timer_slack() -> None:
    """On Linux, cut this thread's (and its later threads') timer slack from 50 us to 1 us,
    so a sleep or a select wakes when asked rather than up to 50 us later."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):  # no prctl: only time is lost
            ctypes.CDLL(None).prctl(PR_SET_TIMERSLACK, TIMER_SLACK_NS, 0, 0, 0)


@contextlib.contextmanager
def realtime_requested(priority: int = FIFO_PRIORITY, *, pin: bool = True) -> Iterator[list[str]]:
    """Within the block: SCHED_FIFO at ``priority`` for this thread (and the threads it starts
    inside), all memory locked, and, with ``pin``, this thread pinned to the last CPU it may
    use. Yields one phrase per request refused; what was granted is undone on the way out (a
    test's process must not stay real-time)."""
    refused: list[str] = []
    undo: list[Callable[[], object]] = []
    try:
        old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        undo.append(lambda: os.sched_setscheduler(0, old_policy, old_param))
    except (OSError, AttributeError) as exc:
        refused.append(f"SCHED_FIFO ({_why(exc)})")
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
        undo.append(libc.munlockall)
    except (OSError, AttributeError) as exc:
        refused.append(f"mlockall ({_why(exc)})")
    try:
        if pin:
            cpus = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {max(cpus)})
            undo.append(lambda: os.sched_setaffinity(0, cpus))
    except (OSError, AttributeError, ValueError) as exc:
        refused.append(f"CPU affinity ({_why(exc)})")
    try:
        yield refused
    finally:
        for step in reversed(undo):
            with contextlib.suppress(OSError):
                step()


def _why(exc: BaseException) -> str:
    if isinstance(exc, AttributeError):
        return "not on this platform"
    return getattr(exc, "strerror", None) or str(exc)


class SlackCollector:
    """Garbage collection only in the loop's slack, never inside a cycle.

    ``frozen()`` collects once, moves every object alive after set-up into the permanent
    generation (``gc.freeze``) so no later collection walks them, and turns automatic
    collection off; ``collect()``, called between a cycle's end and the next deadline, runs
    the young generations when they have reached the thresholds automatic collection would
    have used. ``in_cycle`` counts collections that ran anyway while a cycle was under way
    (``cycle_started``/``cycle_ended``): none is the goal, and a measurement.
    """

    def __init__(self) -> None:
        self.in_cycle = 0
        self._in_slack = True
        self._thresholds = gc.get_threshold()

    def _on_gc(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start" and not self._in_slack:
            self.in_cycle += 1

    @contextlib.contextmanager
    def frozen(self) -> Iterator[None]:
        was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        gc.callbacks.append(self._on_gc)
        try:
            yield
        finally:
            gc.callbacks.remove(self._on_gc)
            gc.unfreeze()
            if was_enabled:
                gc.enable()

    def cycle_started(self) -> None:
        self._in_slack = False

    def cycle_ended(self) -> None:
        self._in_slack = True

    @property
    def overdue(self) -> bool:
        """Ten times the young generation's threshold allocated without a collection: a loop
        that never has slack still collects between its cycles."""
        return gc.get_count()[0] >= OVERDUE_FACTOR * self._thresholds[0]

    def collect(self) -> None:
        """Collect the generations that are due (none if the young one is not)."""
        count0, count1, count2 = gc.get_count()
        t0, t1, t2 = self._thresholds
        if count0 >= t0:
            gc.collect(2 if count2 >= t2 else 1 if count1 >= t1 else 0)
