"""The cycles' clock: absolute deadlines (start + k periods), and the wait for the next.

An overrun starts the next cycle at once, but skips every deadline that has passed entirely
rather than burst through them to catch up.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from twip_hil.clock import Clock

STOP_CHECK_S = 0.05  # a stop request ends a long wait between cycles within this


class Deadlines:
    """Where the cycles stand against their deadlines: ``slot`` k is the deadline
    ``t0 + k`` periods the cycle under way belongs to; ``next_s`` is the next cycle's."""

    __slots__ = ("end_s", "next_s", "period_s", "slot", "t0")

    def __init__(self, t0: float, period_s: float, duration_s: float | None) -> None:
        self.t0 = t0
        self.period_s = period_s
        self.end_s = t0 + duration_s if duration_s is not None else math.inf
        self.slot = 0
        self.next_s = t0

    @property
    def cycle_end_s(self) -> float:
        """The deadline by which the cycle under way should be done."""
        return self.t0 + (self.slot + 1) * self.period_s

    def close(self, done_s: float) -> tuple[bool, int]:
        """The cycle under way ended at ``done_s``: (overrun, deadlines missed entirely);
        ``next_s`` is the first deadline still ahead."""
        t0, period = self.t0, self.period_s
        self.slot += 1
        overrun = done_s > t0 + self.slot * period
        missed = math.floor((done_s - t0) / period) - self.slot if overrun else 0
        self.slot += missed
        self.next_s = t0 + self.slot * period
        return overrun, missed

    @property
    def finished(self) -> bool:
        """The next deadline is the duration's end (or past it)."""
        return self.next_s >= self.end_s - 1e-9


def sleep_until(clock: Clock, t_s: float, stopping: Callable[[], bool]) -> None:
    """``clock.sleep_until``; a real-time wait longer than STOP_CHECK_S (a slow rate) is
    taken in slices, so that a stop request (``stopping()``) ends it within one."""
    if not clock.simulated:
        while not stopping() and t_s - clock.now() > STOP_CHECK_S:
            time.sleep(STOP_CHECK_S)
        if stopping():
            return
    clock.sleep_until(t_s)
