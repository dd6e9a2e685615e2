"""The select scheduler: every EPOS line (and an awaited IMU poll) served at once by one
thread, so the drives' handshakes overlap and a cycle costs the slowest line's time."""

from __future__ import annotations

import time
from collections.abc import Callable

from protocols import epos, gx1
from twip_hil.clock import Clock
from twip_hil.host.drivers.errors import DeviceRefused, NoAnswer
from twip_hil.host.drivers.imu import Gx1Imu
from twip_hil.host.drivers.line import EposLine, describe_request
from twip_hil.host.drivers.ports import wait_readable

IDLE_MIN_S = 0.0005  # silence ahead on every line that an exchange's idle() may use
STALL_GRACE_S = 0.02  # waking this much later than planned means this process was stalled
QUIET_POLL_S = 0.005  # on a simulated clock, how often a wait asks whether the world is quiet


class _Wait:
    """What one ``Exchange.run`` has to wait for beyond its lines' deadlines: its end, the
    IMU's poll replies, and on a simulated clock the world's quiet."""

    __slots__ = ("after_s", "budget_s", "end", "imu_began", "imu_end", "quiet")

    def __init__(
        self,
        now: float,
        budget_s: float,
        imu_within_s: float,
        quiet: Callable[[], bool] | None,
        after_s: float,
    ) -> None:
        self.budget_s = budget_s
        self.end = now + budget_s
        self.imu_began, self.imu_end = now, now + imu_within_s
        self.quiet = quiet
        self.after_s = after_s


def _quiet_ahead(lines: list[EposLine], now: float) -> bool:
    """Every busy line has IDLE_MIN_S of silence ahead: no answer can be in before then."""
    return all(line.quiet_until - now >= IDLE_MIN_S for line in lines if line.busy)


class Exchange:
    """Serves several EPOS lines at once: one thread, one ``select`` over every port, so the
    drives' handshakes overlap and a cycle costs the slowest line's time, not the sum.

    The IMU stream is not read here: the kernel buffers it (a pty or UART holds seconds of
    it) and the loop takes it all at the start of each cycle, rather than waking for every
    millisecond's chunk. Only a poll reply that must arrive before a simulated clock moves
    on is waited for. Handshake timeouts run on real monotonic time even under a simulated
    clock: they are about the wire.
    """

    def __init__(self, clock: Clock, lines: list[EposLine], imu: Gx1Imu | None = None):
        self._clock = clock
        self.lines = lines
        self.imu = imu
        self.imu_samples: list[gx1.EulerAccelRate] = []
        self._line_of = {line.fileno(): line for line in lines}  # the lines still watched
        self._line_fds = list(self._line_of)
        self._imu_fd = imu.fileno() if imu is not None else None
        for line in lines:
            line.on_lost = self._forget

    def _forget(self, line: EposLine) -> None:
        """Stop watching a lost line: a hung-up port stays readable, and would spin select."""
        self._line_of = {fd: ln for fd, ln in self._line_of.items() if ln is not line}
        self._line_fds = list(self._line_of)

    def take_imu_samples(self) -> list[gx1.EulerAccelRate]:
        """Samples that came with awaited poll replies since the last call."""
        samples, self.imu_samples = self.imu_samples, []
        return samples

    def run(
        self,
        step_timeout_s: float,
        *,
        imu_reply_within_s: float | None = None,
        within_s: float | None = None,
        idle: Callable[[], None] | None = None,
        quiet_after_s: float | None = None,
    ) -> None:
        """Run every queued transaction to its end, each handshake step bounded by
        ``step_timeout_s`` (real time), each transaction tried ``retries + 1`` times.

        ``imu_reply_within_s`` also waits that long at most for the IMU's outstanding poll
        replies (on a simulated clock the answer must come before time moves on).
        ``within_s`` bounds the whole (default: every step of every try of the longest
        queue); what is still unsettled then is given up. ``idle()`` is called once, the
        first time every busy line has IDLE_MIN_S of silence ahead (``quiet_until``): work
        done there costs the cycle nothing, where after the exchange it would lengthen it.

        ``quiet_after_s``, on a simulated clock whose world says it is quiet (nothing in
        flight: no answer can come), ends a step's wait that long after it began instead
        of at its deadline: past the drive's frame timeout, so that a retry finds the drive
        has dropped a broken frame, as it would have at the deadline.
        """
        now = time.monotonic()
        if within_s is None:
            tries = 1 + max(line.retries for line in self.lines)
            queued = max(len(line) for line in self.lines)
            within_s = step_timeout_s * 4 * tries * max(queued, 1)
        # Only a simulated clock (its world) can tell that nothing is in flight.
        quiet = self._clock.quiet if quiet_after_s is not None else None
        w = _Wait(now, within_s, imu_reply_within_s or 0.0, quiet, quiet_after_s or 0.0)
        lines, imu = self.lines, self.imu
        for line in lines:
            line.start(now, step_timeout_s)
            line.flush(now)
        end, imu_end = w.end, w.imu_end
        # Only an awaited poll reply (a simulated clock's) makes the IMU's port one to watch.
        poll_imu = imu is not None and imu_end > now
        monotonic = time.monotonic
        while True:
            # One pass over the lines a turn: whether any is busy, and the earliest deadline.
            waiting_imu = poll_imu and imu.polls_outstanding > 0 and now < imu_end
            wake = imu_end if waiting_imu and imu_end < end else end
            busy = False
            for line in lines:
                if line.busy:
                    busy = True
                    tx = line.tx
                    if tx is not None and (deadline := tx.deadline) is not None and deadline < wake:
                        wake = deadline
            if not busy and not waiting_imu:
                return
            if idle is not None and busy and _quiet_ahead(lines, now):
                idle()
                idle = None
            fds = [*self._line_fds, self._imu_fd] if waiting_imu else self._line_fds
            wait_s = wake - monotonic()
            if quiet is not None and wait_s > QUIET_POLL_S:
                wait_s = QUIET_POLL_S
            readable = wait_readable(fds, wait_s)
            now = monotonic()
            if not readable:
                if quiet is not None and now < wake:
                    self._unless_quiet(w, now, waiting_imu, fds)
                    imu_end = w.imu_end
                    continue
                if now - wake > STALL_GRACE_S:
                    readable, now = self._after_stall(w, now, fds, wake)
                    end = w.end
                    if not readable:
                        continue
            self._feed(readable, now, wake)
            if waiting_imu and self._imu_fd in readable:
                self.imu_samples += imu.pump(self._clock.now())
            if now >= end:
                for line in lines:
                    if line.busy:
                        line.abandon(f"no answer within {w.budget_s * 1000:.0f} ms")
                return

    def _feed(self, readable: list[int], now: float, wake: float) -> None:
        """Feed each readable line what came (its bytes are checked against its deadline as
        they are fed), and, once the earliest deadline (``wake``) is past, the others theirs;
        a line's next bytes go out as soon as it has them, not held up by another's read."""
        line_of = self._line_of
        if now < wake:
            for fd in readable:
                if (line := line_of.get(fd)) is not None:  # not the IMU's
                    line.receive(now)
            return
        for fd, line in line_of.items():
            if fd in readable:
                line.receive(now)
            elif (tx := line.tx) is not None and tx.deadline is not None and now >= tx.deadline:
                line.expire(now)

    def _unless_quiet(self, w: _Wait, now: float, waiting_imu: bool, fds: list[int]) -> None:
        """Nothing came in a poll's time on a simulated clock: only a wait old enough asks;
        then the world must be quiet and nothing arrived meanwhile: what it waits for was
        lost, and the wait ends now, as its deadline would have ended it."""
        after_s = w.after_s
        old = [
            ln
            for ln in self.lines
            if ln.busy and (t := ln.step_began_s) is not None and now - t >= after_s
        ]
        imu_lost = waiting_imu and now - w.imu_began >= after_s
        assert w.quiet is not None
        if (old or imu_lost) and w.quiet() and not wait_readable(fds, 0.0):
            for line in old:
                line.expire(now)
            if imu_lost:
                w.imu_end = now

    def _after_stall(
        self, w: _Wait, now: float, fds: list[int], wake: float
    ) -> tuple[list[int], float]:
        """This process woke well after it meant to: the machine stalled it, and the device
        may have been stalled with it. A deadline that passed unseen is no evidence against
        the device: look once more, briefly, before judging. What is readable then, and
        when the look ended."""
        w.end += now - wake
        readable = wait_readable(fds, STALL_GRACE_S)
        now = time.monotonic()
        if not readable:
            for line in self.lines:
                if line.busy:
                    line.postpone(now + STALL_GRACE_S)
        return readable, now

    def call(
        self, line: EposLine, request: epos.Request, timeout_s: float, retries: int | None = None
    ) -> epos.Response:
        """One blocking transaction; a line failure or an abort code is a ``DeviceFault``."""
        pending = line.submit(request, retries)
        self.run(timeout_s)
        outcome = pending.outcome
        if isinstance(outcome, epos.TransactionFailure) or outcome is None:
            tries = len(pending.failures)
            raise NoAnswer(
                line.role,
                f"{line.role}: {describe_request(request)} failed after {tries} tries: "
                f"{pending.failures[-1] if pending.failures else outcome}",
            )
        if isinstance(outcome, epos.Acknowledged):
            return epos.WriteObjectResponse(0)
        if not outcome.ok:
            raise DeviceRefused(
                f"{line.role}: {describe_request(request)} refused: 0x{outcome.error_code:08X} "
                f"{epos.abort_message(outcome.error_code)}"
            )
        return outcome
