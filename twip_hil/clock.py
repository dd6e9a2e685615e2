"""Injected time: the loop, the plant and the fakes all read one clock.

A real clock follows ``time.monotonic``; a simulated clock only moves when its owner
calls ``sleep_until``, which makes closed-loop runs deterministic and faster than real time.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol


class Clock(Protocol):
    """What the loop, the recorder and the drivers read: seconds, whether simulated, and
    whether the world is quiet (nothing in flight that a waiting host could receive)."""

    simulated: bool

    def now(self) -> float: ...

    def sleep_until(self, t_s: float) -> None: ...

    def quiet(self) -> bool:
        """True only when the world can tell that nothing is in flight, so that a wait for
        an answer is in vain; a real world never can (False)."""
        ...


class RealClock:
    """Monotonic wall time. ``sleep_until`` sleeps, then spins the last ``spin_s``.

    No spin by default: with the timer slack cut (``twip_hil.host.realtime``) a sleep wakes
    within tens of microseconds, and every microsecond spun is host CPU the cycle pays.
    """

    simulated = False

    # The monotonic clock itself, not a method around it: the taps and drivers read the clock
    # at every chunk of a handshake.
    now = staticmethod(time.monotonic)

    def __init__(self, spin_s: float = 0.0) -> None:
        self._spin_s = spin_s

    def quiet(self) -> bool:
        """The wire's far end is hardware: something may always be in flight."""
        return False

    def sleep_until(self, t_s: float) -> None:
        remaining = t_s - time.monotonic()
        if remaining > self._spin_s:
            time.sleep(remaining - self._spin_s)
        while time.monotonic() < t_s:
            pass


class SimClock:
    """Simulated time in seconds, advanced only by ``sleep_until``.

    Subscribers (the plant, emulated devices) are called synchronously with the new time,
    in subscription order, before ``sleep_until`` returns. The simulated world also says
    when it is ``quiet``: nothing in flight, so a host waiting for an answer waits in vain,
    and need not wait out a timeout sized for hardware and for a machine's stalls.
    """

    simulated = True

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_s = start_s
        self._subscribers: list[Callable[[float], None]] = []
        self._quiet_probes: list[Callable[[], bool]] = []
        self._lock = threading.Lock()

    def add_quiet_probe(self, probe: Callable[[], bool]) -> None:
        """``probe()`` is True while a part of the world (a device reactor) has nothing in
        flight."""
        self._quiet_probes.append(probe)

    def quiet(self) -> bool:
        """Every part of the world has nothing in flight; False with none registered."""
        probes = self._quiet_probes
        return bool(probes) and all(probe() for probe in probes)

    def now(self) -> float:
        return self._now_s

    def subscribe(self, on_advance: Callable[[float], None]) -> None:
        self._subscribers.append(on_advance)

    def sleep_until(self, t_s: float) -> None:
        with self._lock:
            if t_s <= self._now_s:
                return
            self._now_s = t_s
            for on_advance in self._subscribers:
                on_advance(t_s)
