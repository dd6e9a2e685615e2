"""The fixed-rate cycles: read, control, write; timing.

Each cycle takes the newest IMU sample and the wheel velocities read in the cycle before,
computes the torque, and then, with the two drives served in parallel and the IMU stream
taken as it comes, writes both current setpoints and reads both velocities back. A cycle's
log is held and written while the next one waits on the wire (``Recorder.hold``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from twip_hil.clock import Clock
from twip_hil.control.guard import GuardedController
from twip_hil.control.model import saturate
from twip_hil.host.config import RunConfig
from twip_hil.host.conventions import motor_currents_mA
from twip_hil.host.loop.deadlines import Deadlines, sleep_until
from twip_hil.host.loop.drives import DriveCycle
from twip_hil.host.loop.faults import Fault
from twip_hil.host.loop.monitor import ImuWatch, TiltWatch
from twip_hil.host.loop.robot import HostRobot
from twip_hil.host.realtime import SlackCollector
from twip_hil.host.shutdown import step_timeout_s
from twip_hil.host.status import StatusLine
from twip_hil.host.watchdog import HANG_GRACE_S, Watchdog
from twip_hil.host.wiring import ResponseCheck
from twip_hil.record.messages import control_message, loop_message

GC_MARGIN_S = 0.002  # collect in the slack only when this much of it is left


class Cycles:
    """Runs the controller against ``robot`` cycle after cycle, until the duration is over
    or ``stopping()``; ``cycles`` and ``overruns`` count them."""

    def __init__(
        self,
        config: RunConfig,
        clock: Clock,
        robot: HostRobot,
        controller: GuardedController,
        recorder: Any,
        imu: ImuWatch,
        collector: SlackCollector,
        stopping: Callable[[], bool],
        *,
        dry_run: bool,
        truth: Callable[[], dict[str, float]] | None,
        status: StatusLine | None,
    ) -> None:
        self._config, self._clock, self._robot = config, clock, robot
        self._controller, self._recorder, self._imu = controller, recorder, imu
        self._collector, self._stopping = collector, stopping
        self._dry_run, self._truth, self._status = dry_run, truth, status
        self._period_s = 1.0 / config.loop.rate_hz
        self._tilt = TiltWatch(config.loop)
        self._drives = DriveCycle(robot, config.drives, config.params)
        self._wiring = ResponseCheck(config.params)
        self._polarities = (config.drives.left_polarity, config.drives.right_polarity)
        self.watchdog: Watchdog | None = None
        self.call_deadline_s = 0.0  # the deadline of the controller call under way
        self.cycles = 0
        self.overruns = 0
        d, simulated = config.drives, clock.simulated
        self._poll_mode = robot.imu.mode == "poll"
        self._imu_reply_s = config.imu.timeout_s if self._poll_mode and simulated else None
        # Simulated time has no deadline to protect: wait as patiently as during setup, so a
        # machine's stall is never taken for a dead drive, but only while the simulated world
        # has something in flight; once it is quiet, no answer can come, and a step ends once
        # the drive's frame timeout is past. Real time: the short in-loop bound.
        self._step_s = d.timeout_s if simulated else d.cycle_timeout_s
        self._quiet_after_s = step_timeout_s(d.frame_timeout_ms) if simulated else None
        # A cycle's log is written while the next one waits on the wire (``Recorder.hold``):
        # not in the time between the last answer and the next deadline, which is the rate's.
        self._held_writer = None if simulated else recorder.write_held

    def run(self) -> None:
        """The cycles, each on its deadline, garbage collected in the slack between them."""
        clock, collector = self._clock, self._collector
        self._drives.read_velocities(self._config.drives.timeout_s)
        deadlines = Deadlines(clock.now(), self._period_s, self._config.loop.duration_s)
        previous_start = deadlines.t0 - self._period_s
        while not self._stopping():
            start = clock.now()
            self._cycle(start, start - previous_start, deadlines)
            previous_start = start
            if deadlines.finished:
                break
            if clock.now() < deadlines.next_s - GC_MARGIN_S or collector.overdue:
                collector.collect()
            sleep_until(clock, deadlines.next_s, self._stopping)

    def _cycle(self, start: float, period_s: float, deadlines: Deadlines) -> None:
        """One cycle, begun at ``start`` (``period_s`` after the one before)."""
        clock, r, rec, collector = self._clock, self._robot, self._recorder, self._collector
        params = self._config.params
        cpu0 = time.thread_time()
        collector.cycle_started()
        gc_before = collector.in_cycle
        wake_late_s = start - deadlines.next_s
        theta, theta_dot = self._imu.read(start)
        self._tilt.check(theta, start)
        phi_dot = self._drives.phi_dot_rad_s

        c0 = time.perf_counter()
        tau_asked, terms = self._law(theta, theta_dot, phi_dot, deadlines)
        tau_sent = saturate(params, tau_asked)
        currents = motor_currents_mA(tau_sent, params, self._polarities)
        compute_us = (time.perf_counter() - c0) * 1e6
        if not self._dry_run and (why := self._wiring.observe(start, theta, theta_dot, phi_dot)):
            raise Fault(why)

        self._drives.queue(self.cycles, None if self._dry_run else currents)
        if self._poll_mode:
            r.imu.poll(start, give_up_s=0.5 * self._period_s)  # one cycle unanswered: lost
        i0 = time.perf_counter()
        r.exchange.run(
            self._step_s,
            imu_reply_within_s=self._imu_reply_s,
            idle=self._held_writer,
            quiet_after_s=self._quiet_after_s,
        )
        io_us = (time.perf_counter() - i0) * 1e6
        rec.write_held()  # if the lines gave it no silence to be written in

        # This cycle's messages, written at once.
        messages = [] if self._dry_run else self._drives.commands(currents)
        try:
            self._drives.settle(messages)
        except Fault:
            rec.write_all(messages, start)  # what the cycle holds so far
            raise
        control = control_message(
            theta_rad=theta,
            theta_dot_rad_s=theta_dot,
            phi_dot_rad_s=phi_dot,
            phi_dot_ref_rad_s=self._config.loop.phi_dot_ref_rad_s,
            tau_asked_Nm=tau_asked,
            tau_sent_Nm=tau_sent,
            controller=self._controller.name,
            terms=terms,
        )
        messages.append(("/control", control))
        if self._truth is not None:
            messages.append(("/plant/truth", self._truth()))

        done = clock.now()
        collector.cycle_ended()
        overrun, missed = deadlines.close(done)
        self.overruns += overrun
        timing = loop_message(
            cycle=self.cycles,
            period_us=period_s * 1e6,
            compute_us=compute_us,
            io_us=io_us,
            overrun=overrun,
            missed=missed,
            wake_late_us=wake_late_s * 1e6,
            cpu_us=(time.thread_time() - cpu0) * 1e6,
            gc_in_cycle=collector.in_cycle - gc_before,
        )
        messages.append(("/loop", timing))
        rec.hold(messages, start)  # written in the next exchange's silence
        self.cycles += 1
        if self._status is not None:
            elapsed = done - deadlines.t0
            rate = self.cycles / elapsed if elapsed > 0 else 0.0
            self._status.update(elapsed, theta, tau_sent, rate, self.overruns)

    def _law(
        self, theta: float, theta_dot: float, phi_dot: float, deadlines: Deadlines
    ) -> tuple[float, dict[str, float]]:
        """The controller's torque and terms, the watchdog set on the cycle's deadline."""
        watchdog = self.watchdog
        if watchdog is not None:  # the real clock's time is time.monotonic()
            self.call_deadline_s = deadlines.cycle_end_s
            watchdog.enter(self.call_deadline_s + HANG_GRACE_S)
        ref = self._config.loop.phi_dot_ref_rad_s
        result = self._controller.evaluate(theta, theta_dot, phi_dot, ref)
        if watchdog is not None:
            watchdog.leave()
        return result
