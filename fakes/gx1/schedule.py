"""When the emulated 3DM-GX1 samples and answers: its calculation cycles, continuous mode's
frames, and its service on the line's reactor.

The device counts internal calculation cycles from power-up (construction); the timer ticks
once per cycle and every reply carries the sample of the latest cycle at or before the time
it is answered. Continuous mode sends the ack, then one frame per cycle, never two for the
same cycle, one after the other on the line (so never faster than the wire either). On a
real-time clock a late device skips the cycles it missed; on a simulated clock it samples the
plant at each cycle as the clock advances and, when it wakes, sends the frames of every cycle
that has passed (spaced by at least their wire time in simulated time). On a real-time clock
a frame that would end on the wire less than ``MERGE_S`` before the next cycle's instant
starts late enough to end at it (0.56 ms later for 0x31 at 38400 and the default cycle): its
release to the host and the next cycle's sample then take one wake-up of the devices' thread,
not two, which a busy machine would delay each. The plant is sampled
exactly at each cycle when the IMU is started before the world (its clock subscription then
runs first and advances the world to each cycle's time); started after, the cycles passed in
one clock advance all see the plant as at the end of that advance.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol

from fakes.gx1.sensor import SAMPLES_KEPT, SensorModel
from fakes.ports import Line
from fakes.reactor import Timer
from fakes.world import Clock, World
from protocols import BITS_PER_BYTE, gx1
from protocols.gx1 import Command

_SIM_POLL_S = 0.001  # real seconds between looks at a simulated clock
MERGE_S = 0.001  # a frame is held this long at most to end at the next cycle's instant


@dataclass(frozen=True)
class Cycles:
    """The calculation cycles, counted from power-up at ``t0_s``."""

    t0_s: float
    cycle_s: float

    def at(self, t_s: float) -> int:
        """Index of the latest cycle at or before ``t_s``."""
        return max(0, math.floor((t_s - self.t0_s) / self.cycle_s + 1e-9))

    def start_s(self, k: int) -> float:
        return self.t0_s + k * self.cycle_s


class ContinuousStream:
    """Which cycles continuous mode sends a frame for, and when the next one is due."""

    def __init__(self, cycles: Cycles, byte_s: float, *, simulated: bool) -> None:
        self.command: Command | None = None
        self._cycles = cycles
        self._byte_s = byte_s
        self._simulated = simulated
        self._last_cycle = -1  # the latest cycle sent, or passed over
        self._wire_free_s = -math.inf  # simulated time at which the last catch-up frame ends

    def start(self, command: Command, now: float) -> None:
        """Stream ``command``, its ack sent at ``now``: the first frame comes with the next
        cycle, after the ack on the wire."""
        self.command = command
        self._last_cycle = self._cycles.at(now)
        self._wire_free_s = now + gx1.REPLY_LENGTH[Command.CONTINUOUS] * self._byte_s

    def stop(self) -> None:
        self.command = None

    def skip_to(self, k: int) -> None:
        """No frames for the cycles up to ``k`` (spent doing something else)."""
        self._last_cycle = k

    def next_due_s(self) -> float:
        if self.command is None:
            return math.inf
        return self._cycles.start_s(self._last_cycle + 1)

    def due(self, now: float) -> list[int]:
        """The cycles whose frames go out at ``now``: on a real-time clock the latest only
        (the line paces it), on a simulated one every cycle passed that the wire had room
        for."""
        current = self._cycles.at(now)
        if self.command is None or current <= self._last_cycle:
            return []
        first = self._last_cycle + 1
        self._last_cycle = current
        if not self._simulated:
            return [current]
        frame_s = gx1.REPLY_LENGTH[self.command] * self._byte_s
        due = []
        for k in range(max(first, current - SAMPLES_KEPT + 1), current + 1):
            t_k = self._cycles.start_s(k)
            if t_k >= self._wire_free_s:
                due.append(k)
                self._wire_free_s = t_k + frame_s
        return due


class Served(Protocol):
    """The device logic a ``Gx1Service`` serves (``fakes.gx1.device.EmulatedGx1``)."""

    def handle(self, data: bytes, now: float) -> bytes: ...

    def poll(self, now: float) -> bytes: ...

    def next_due_s(self) -> float: ...


class Gx1Service:
    """Serves the device logic on its line's reactor: the host's bytes in, replies out once
    the command has arrived (and a slow device has thought), and ``poll`` again when it has
    something due. On a simulated clock it also samples the plant at every cycle passed."""

    def __init__(
        self,
        device: Served,
        line: Line,
        clock: Clock,
        *,
        cycles: Cycles,
        sensor: SensorModel,
        world: World,
        respond_s: float,
    ) -> None:
        self._device = device
        self._line = line
        self._clock = clock
        self._cycles = cycles
        self._sensor = sensor
        self._world = world
        self._respond_s = respond_s
        self._sim_now_s = cycles.t0_s  # simulated: the time sampled up to
        self._running = False
        self._poll_timer: Timer | None = None
        self.error: BaseException | None = None  # what ended the service, if anything

    def start(self) -> None:
        if self._running:
            return
        self._running = True
        if self._clock.simulated:
            self._sim_now_s = self._clock.now()
            self._sensor.sample(self._cycles.at(self._sim_now_s))
            self._clock.subscribe(self._on_advance)
        self._line.serve(self._on_bytes)
        self._schedule_poll()

    def stop(self) -> None:
        """Stop serving; idempotent. Once it returns, nothing more is sent."""
        self._running = False
        self._line.unserve()
        if self._poll_timer is not None:
            self._line.reactor.cancel(self._poll_timer)

    def _now(self) -> float:
        return self._sim_now_s if self._clock.simulated else self._clock.now()

    def _schedule_poll(self) -> None:
        """Look again when ``poll`` has something due and the line has sent what it had (a
        late device then skips the cycles it missed); on a simulated clock, every
        ``_SIM_POLL_S`` while something is due."""
        if self._poll_timer is not None:
            self._poll_timer.cancel()
            self._poll_timer = None
        due_s = self._device.next_due_s()
        if not self._running or due_s == math.inf:
            return
        if self._clock.simulated:
            at_s = time.monotonic() + _SIM_POLL_S
        else:
            at_s = max(time.monotonic() + due_s - self._now(), self._line.wire_free_s)
        self._poll_timer = self._line.reactor.call_at(at_s, self._on_poll)

    def _on_poll(self) -> None:
        self._poll_timer = None
        if not self._running:
            return
        try:
            out = self._device.poll(self._now())
            if out:
                self._line.send(out, self._merged_start_s(len(out)))
        except Exception as exc:  # a broken line ends the device; the owner reads .error
            self._fail(exc)
            return
        self._schedule_poll()

    def _merged_start_s(self, n_bytes: int) -> float | None:
        """When (time.monotonic) what ``poll`` gave starts on the wire: so as to end at the
        next cycle's instant if it would end less than ``MERGE_S`` before it, else as soon
        as the wire is free (None)."""
        if self._clock.simulated:
            return None
        now_s = time.monotonic()
        wire_s = n_bytes * BITS_PER_BYTE / self._line.baud
        next_s = now_s + self._device.next_due_s() - self._now()
        end_s = max(now_s, self._line.wire_free_s) + wire_s
        return next_s - wire_s if end_s < next_s <= end_s + MERGE_S else None

    def _on_bytes(self, data: bytes) -> None:
        if not self._running:
            return
        try:
            out = self._device.handle(data, self._now())
            if out:  # once the command has arrived, and a slow device has thought
                start_s = self._line.arrived_s
                if self._respond_s > 0.0 and not self._clock.simulated:
                    start_s = max(start_s, time.monotonic() + self._respond_s)
                self._line.send(out, start_s)
        except Exception as exc:  # a broken line ends the device; the owner reads .error
            self._fail(exc)
            return
        self._schedule_poll()

    def _fail(self, exc: Exception) -> None:
        self.error = exc
        self._running = False
        self._line.unserve()

    def _on_advance(self, t_s: float) -> None:
        """Simulated clock: sample the plant at every cycle the clock has just passed."""
        if not self._running:
            return
        cycles = self._cycles
        last, now = cycles.at(self._sim_now_s), cycles.at(t_s)
        for k in range(max(last + 1, now - SAMPLES_KEPT + 1), now + 1):
            self._world.advance_to(cycles.start_s(k))
            self._sensor.sample(k)
        self._sim_now_s = t_s
