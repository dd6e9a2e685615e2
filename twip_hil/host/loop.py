"""The fixed-rate runner: read, control, write; safety; timing.

Each cycle takes the newest IMU sample and the wheel velocities read in the cycle before,
computes the torque, and then, with the two drives served in parallel and the IMU stream
taken as it comes, writes both current setpoints and reads both velocities back. Deadlines
are absolute (start + k periods); an overrun skips the missed deadlines rather than bursting.

The drives are enabled only once the robot is within the arming limit (``_arm``): until
then the IMU is read and logged, and nothing is commanded.

Whatever ends the run (the duration, a fault, a stop request, an exception), ``run`` leaves
every drive it can reach at zero current with its power stage off (``shutdown``), and makes
an unreachable drive part of the fault reason, before it returns.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from protocols import epos, gx1
from twip_hil.clock import Clock
from twip_hil.control.guard import ControllerFault, GuardedController
from twip_hil.control.model import saturate
from twip_hil.errors import RunFault
from twip_hil.host.config import RunConfig
from twip_hil.host.conventions import Mounting, motor_currents_mA, wheel_speed_rad_s
from twip_hil.host.drivers import (
    DeviceFault,
    EposDrive,
    EposLine,
    Exchange,
    Gx1Imu,
    Pending,
    restore_frame_timeout,
    set_frame_timeout,
)
from twip_hil.host.realtime import SlackCollector, cut_timer_slack, realtime_requested
from twip_hil.host.shutdown import DriveEnd, step_timeout_s, stop_drives
from twip_hil.host.status import StatusLine
from twip_hil.host.watchdog import HANG_GRACE_S, ControllerHung, Watchdog
from twip_hil.host.wiring import ResponseCheck, check_node_ids, other_device_named
from twip_hil.record.messages import (
    DRIVE_END,
    control_message,
    drive_end_message,
    loop_message,
)

TILT_HYSTERESIS_DEG = 2.0
# A robot lying exactly at the tilt limit reads, rounded to the IMU's count, up to half a
# count short of it; a reading one count more inside still counts as at the limit.
TILT_SLACK_RAD = 1.5 * gx1.ANGLE_RAD_PER_COUNT
GC_MARGIN_S = 0.002  # collect in the slack only when this much of it is left
STOP_CHECK_S = 0.05  # a stop request ends a long wait between cycles within this


class Fault(RunFault):
    """Ends the run with exit status 1; the message is the one-line reason."""


class _Stopped(Exception):
    """A stop was requested while setting up."""


# --- the host side of the robot ----------------------------------------------------------------


@dataclass
class HostRobot:
    """The opened devices: the IMU, both drives, and the exchange that serves their lines."""

    imu: Gx1Imu
    left: EposDrive
    right: EposDrive
    exchange: Exchange


class Runner:
    """Runs the controller against a ``HostRobot`` on an injected clock, recording it all."""

    def __init__(
        self,
        config: RunConfig,
        clock: Clock,
        robot: HostRobot,
        controller: Any,
        recorder: Any,
        *,
        dry_run: bool = False,
        truth: Callable[[], dict[str, float]] | None = None,
        status: StatusLine | None = None,
    ) -> None:
        self.config = config
        self.clock = clock
        self.robot = robot
        self.controller = GuardedController(controller)
        self.recorder = recorder
        self.dry_run = dry_run
        self.truth = truth
        self.status = status
        self.period_s = 1.0 / config.loop.rate_hz
        d = config.drives
        self._polarities = (d.left_polarity, d.right_polarity)
        self._mounting = Mounting(config.imu)
        self._stop_reason: str | None = None
        self._stop_is_fault = True
        self.drive_ends: list[DriveEnd] = []
        self._frame_timeouts_ms: dict[EposLine, int] = {}
        self._tilted_since: float | None = None
        self._imu_errors = 0  # bad checksums already reported
        self.cycles = 0
        self.overruns = 0
        self.collector = SlackCollector()
        self._watchdog: Watchdog | None = None
        self._call_deadline_s = 0.0  # the deadline of the controller call under way
        self._hang_stop: tuple[float, list[DriveEnd]] | None = None  # the watchdog's stop
        self._wiring = ResponseCheck(config.params)

    def request_stop(self, reason: str, *, fault: bool = True) -> None:
        """Ask the run to end at its next step (safe from a signal handler); ``fault=False``
        makes it the run's normal end (Ctrl-C on a run without a duration)."""
        if self._stop_reason is None:
            self._stop_reason = reason
            self._stop_is_fault = fault

    def _check_stop(self) -> None:
        if self._stop_reason is not None:
            raise _Stopped

    # --- the run --------------------------------------------------------------------------

    def run(self) -> str | None:
        """Set up, loop, shut down. Returns the fault reason, or None if the run completed."""
        reason: str | None = None
        try:
            with other_device_named(self.robot, self.config):
                self._setup()
            self._loop()
        except _Stopped:
            pass
        except Fault as exc:
            reason = str(exc)
        except DeviceFault as exc:
            reason = str(exc)
        except ControllerFault as exc:
            reason = str(exc)
            if exc.details:
                self.recorder.event("error", "traceback", exc.details)
        except ControllerHung:
            reason = self._hang_reason()
        except KeyboardInterrupt:
            reason = "interrupted"
        except Exception as exc:  # the log and the drives must survive any bug
            reason = f"internal error: {type(exc).__name__}: {exc}"
            self.recorder.event("error", "fault", traceback.format_exc())
        finally:
            self.drive_ends = self._shutdown()
        if reason is None and self._stop_reason is not None and self._stop_is_fault:
            reason = self._stop_reason
        # A drive never enabled holds no current: its line's failure is said already.
        unreachable = [e.reason() for e in self.drive_ends if not e.disabled and e.ever_enabled]
        if unreachable:
            reason = "; ".join([reason, *unreachable] if reason else unreachable)
        if reason is not None:
            self.recorder.event("error", "fault", reason)
        elif self._stop_reason is not None:
            self.recorder.event(
                "info", "state", f"run {self._stop_reason} after {self.cycles} cycles"
            )
        else:
            self.recorder.event("info", "state", f"run completed: {self.cycles} cycles")
        if self.status is not None:
            self.status.close()
        return reason

    def _setup(self) -> None:
        r, rec = self.robot, self.recorder
        self._check_stop()
        info = r.imu.setup()
        rec.event(
            "info",
            "state",
            f"imu: 3DM-GX1 firmware {info.firmware}, serial {info.serial_number}, gain scales "
            f"accel {info.gains.accel} gyro {info.gains.gyro} mag {info.gains.mag}, "
            f"{r.imu.mode} mode",
        )
        d = self.config.drives
        for line in r.exchange.lines:
            self._check_stop()
            old = set_frame_timeout(r.exchange, line, d.frame_timeout_ms, d.timeout_s)
            if old is not None:
                self._frame_timeouts_ms[line] = old
                rec.event(
                    "info",
                    "state",
                    f"{line.role}: RS-232 frame timeout {old} -> {d.frame_timeout_ms} ms",
                )
        rec.event("info", "state", check_node_ids(r.exchange, r.left, r.right, self.config))
        for drive in (r.left, r.right):
            self._check_stop()
            d = drive.setup(r.exchange, enable=False)
            rec.event(
                "info",
                "state",
                f"{drive.role}: EPOS hardware 0x{d.hardware_version:04X} software "
                f"0x{d.software_version:04X}, statusword 0x{d.statusword:04X}"
                + (" (dry run: not enabled)" if self.dry_run else ", enabled once armed"),
            )

    def _arm(self) -> None:
        """Wait, a period at a time, until |theta| is at or below ``arm_below_deg``, then
        enable the drives (not in a dry run), so that a robot lying on the ground is never
        swung up at full torque. The IMU is read and logged meanwhile, its silence a fault
        as in the loop; past ``arm_timeout_s`` the run ends on a fault, nothing commanded."""
        cfg, clock, rec = self.config.loop, self.clock, self.recorder
        limit_deg, timeout_s = cfg.arm_below_deg, cfg.arm_timeout_s
        t0 = deadline = clock.now()
        theta = self._waiting_sample(t0)
        if abs(theta) > math.radians(limit_deg):
            rec.event(
                "info",
                "state",
                f"arming: theta {math.degrees(theta):+.1f} deg; the drives stay off until "
                f"|theta| <= {limit_deg:g} deg, for {timeout_s:g} s at most",
            )
        while abs(theta) > math.radians(limit_deg):
            waited_s = clock.now() - t0
            if waited_s >= timeout_s:
                raise Fault(
                    f"not armed: |theta| stayed above {limit_deg:g} deg for {timeout_s:g} s "
                    f"(theta {math.degrees(theta):+.1f} deg); no drive was enabled"
                )
            if self.status is not None:
                self.status.waiting(waited_s, theta, limit_deg)
            deadline = max(deadline + self.period_s, clock.now())
            self.collector.collect()
            self._sleep_until(deadline)
            self._check_stop()
            theta = self._waiting_sample(clock.now())
        rec.event(
            "info",
            "state",
            f"armed: theta {math.degrees(theta):+.1f} deg after {clock.now() - t0:.2f} s"
            + ("; dry run: the drives stay off" if self.dry_run else ": enabling the drives"),
        )
        if not self.dry_run:
            self._enable_drives()

    def _enable_drives(self) -> None:
        r = self.robot
        for drive in (r.left, r.right):
            self._check_stop()
            statusword = drive.enable(r.exchange)
            self.recorder.event(
                "info",
                "state",
                f"{drive.role}: current mode enabled, statusword 0x{statusword:04X}",
            )

    def _waiting_sample(self, now: float) -> float:
        """theta while waiting to arm (``_read_imu``), with the next poll asked for; on a
        simulated clock its reply is awaited, as in the loop, before time moves on."""
        r, d = self.robot, self.config.drives
        theta, _ = self._read_imu(now)
        if r.imu.mode == "poll":
            r.imu.poll(now, give_up_s=0.5 * self.period_s)
            if self.clock.simulated:
                r.exchange.run(
                    d.timeout_s,
                    imu_reply_within_s=self.config.imu.timeout_s,
                    quiet_after_s=step_timeout_s(d.frame_timeout_ms),
                )
        self.recorder.write_held()
        return theta

    def _loop(self) -> None:
        """The arming wait, then the cycles, with the run's real-time requests granted (where
        they are) and garbage collected only in the slack between cycles. The wait comes
        after the set-up's full collection, so that a robot found within the arming limit
        is under control at once, not after it."""
        if not self.clock.simulated:
            cut_timer_slack()
        with contextlib.ExitStack() as stack:
            if self.config.loop.realtime:
                refused = stack.enter_context(realtime_requested())
                if refused:
                    warnings.warn(
                        f"[loop] realtime: the system refused {', '.join(refused)}; the loop "
                        "runs without them",
                        stacklevel=2,
                    )
            stack.enter_context(self.collector.frozen())
            self._arm()
            if not self.clock.simulated:
                watchdog = Watchdog(self._stop_hung, self._exit_stuck)
                self._watchdog = stack.enter_context(watchdog.running())
            self.controller.reset()
            self._cycles()

    def _hang_reason(self) -> str:
        stopped = self._hang_stop
        if stopped is None:
            how = "it was interrupted before the drives were stopped"
        else:
            after_s, ends = stopped
            held = [e.role for e in ends if not e.disabled]
            what = f"the {' and '.join(held)} drive not reached" if held else "both drives stopped"
            how = f"{what} {after_s * 1000:.0f} ms after that deadline, while it hung"
        return (
            f"controller {self.controller.name} did not return within {HANG_GRACE_S:g} s of its "
            f"cycle's deadline: {how}"
        )

    def _exit_stuck(self) -> None:
        """The watchdog's, when the interrupted controller does not let go: the drives are
        stopped; finish the log and end the process (exit 1) rather than wait for it."""
        reason = f"{self._hang_reason()}; it ignored the interrupt, the process ends"
        with contextlib.suppress(Exception):
            self.recorder.event("error", "fault", reason)
            self.recorder.close()
        print(f"twip-hil run: {reason}", file=sys.stderr, flush=True)
        os._exit(1)

    def _stop_hung(self) -> None:
        """The watchdog's: zero and disable the drives while the main thread is stuck in the
        controller (its shutdown does it again, and logs it, once the call is interrupted)."""
        r, d = self.robot, self.config.drives
        ends = stop_drives(
            r.exchange,
            (r.left, r.right),
            budget_s=d.shutdown_timeout_s,
            step_timeout_s=step_timeout_s(d.frame_timeout_ms),
            write=not self.dry_run,
        )
        self._hang_stop = (time.monotonic() - self._call_deadline_s, ends)

    def _cycles(self) -> None:
        cfg, clock, r, rec = self.config.loop, self.clock, self.robot, self.recorder
        collector = self.collector
        period = self.period_s
        params = self.config.params
        ref = cfg.phi_dot_ref_rad_s
        watchdog = self._watchdog
        status_every = self.config.drives.status_every
        poll_mode = r.imu.mode == "poll"
        imu_reply_s = self.config.imu.timeout_s if poll_mode and clock.simulated else None
        # Simulated time has no deadline to protect: wait as patiently as during setup, so a
        # machine's stall is never taken for a dead drive, but only while the simulated world
        # has something in flight; once it is quiet, no answer can come, and a step ends once
        # the drive's frame timeout is past. Real time: the short in-loop bound.
        d = self.config.drives
        step_s = d.timeout_s if clock.simulated else d.cycle_timeout_s
        quiet_after_s = step_timeout_s(d.frame_timeout_ms) if clock.simulated else None
        # A cycle's log is written while the next one waits on the wire (``Recorder.hold``):
        # not in the time between the last answer and the next deadline, which is the rate's.
        held_writer = None if clock.simulated else rec.write_held

        drive_topics = [
            (f"/drive/{d.role}/command", f"/drive/{d.role}/state") for d in (r.left, r.right)
        ]
        rpms = self._initial_rpms()
        phi_dot = wheel_speed_rad_s((rpms[0], rpms[1]), params, self._polarities)
        t0 = clock.now()
        end = t0 + cfg.duration_s if cfg.duration_s is not None else math.inf
        previous_start = t0 - period
        slot = 0  # the deadline this cycle belongs to: t0 + slot periods
        deadline = t0
        while self._stop_reason is None:
            start = clock.now()
            cpu0 = time.thread_time()
            collector.cycle_started()
            gc_before = collector.in_cycle
            theta, theta_dot = self._read_imu(start)
            self._check_tilt(theta, start)

            c0 = time.perf_counter()
            if watchdog is not None:  # the real clock's time is time.monotonic()
                self._call_deadline_s = t0 + (slot + 1) * period
                watchdog.enter(self._call_deadline_s + HANG_GRACE_S)
            tau_asked, terms = self.controller.evaluate(theta, theta_dot, phi_dot, ref)
            if watchdog is not None:
                watchdog.leave()
            tau_sent = saturate(params, tau_asked)
            currents = motor_currents_mA(tau_sent, params, self._polarities)
            compute_us = (time.perf_counter() - c0) * 1e6
            if not self.dry_run and (why := self._wiring.observe(start, theta, theta_dot, phi_dot)):
                raise Fault(why)

            read_status = self.cycles % status_every == 0
            # The actual current half-way between two statusword reads, in the velocity's place.
            read_current = status_every > 1 and self.cycles % status_every == status_every // 2
            setpoints = (None, None) if self.dry_run else currents
            queued = (
                r.left.queue_cycle(setpoints[0], read_status, read_current),
                r.right.queue_cycle(setpoints[1], read_status, read_current),
            )
            if poll_mode:
                r.imu.poll(start, give_up_s=0.5 * period)  # one cycle unanswered: lost
            i0 = time.perf_counter()
            r.exchange.run(
                step_s,
                imu_reply_within_s=imu_reply_s,
                idle=held_writer,
                quiet_after_s=quiet_after_s,
            )
            io_us = (time.perf_counter() - i0) * 1e6
            rec.write_held()  # if the lines gave it no silence to be written in

            messages: list[tuple[str, dict[str, Any]]] = []  # this cycle's, written at once
            if not self.dry_run:  # sent, whatever came of it: the drive may hold it now
                for (command_topic, _), current_mA in zip(drive_topics, currents, strict=True):
                    messages.append((command_topic, {"current_mA": current_mA}))
            try:
                for i, drive in enumerate((r.left, r.right)):
                    rpm, statusword, current_mA = self._settle(drive, queued[i])
                    if rpm is not None:
                        rpms[i] = rpm
                    state = _state_message(rpm, current_mA, statusword)
                    messages.append((drive_topics[i][1], state))
                    if statusword is not None and statusword & epos.StatuswordBit.FAULT:
                        raise Fault(f"{drive.role}: {drive.fault_reason(r.exchange)}")
            except Fault:
                rec.write_all(messages, start)  # what the cycle holds so far
                raise
            control = control_message(
                theta_rad=theta,
                theta_dot_rad_s=theta_dot,
                phi_dot_rad_s=phi_dot,
                phi_dot_ref_rad_s=ref,
                tau_asked_Nm=tau_asked,
                tau_sent_Nm=tau_sent,
                controller=self.controller.name,
                terms=terms,
            )
            messages.append(("/control", control))
            if self.truth is not None:
                messages.append(("/plant/truth", self.truth()))
            phi_dot = wheel_speed_rad_s((rpms[0], rpms[1]), params, self._polarities)

            done = clock.now()
            collector.cycle_ended()
            slot += 1
            overrun = done > t0 + slot * period
            # Late: start the next cycle at once, but skip every deadline that has passed
            # entirely rather than burst through them to catch up.
            missed = math.floor((done - t0) / period) - slot if overrun else 0
            slot += missed
            self.overruns += overrun
            timing = loop_message(
                cycle=self.cycles,
                period_us=(start - previous_start) * 1e6,
                compute_us=compute_us,
                io_us=io_us,
                overrun=overrun,
                missed=missed,
                wake_late_us=(start - deadline) * 1e6,
                cpu_us=(time.thread_time() - cpu0) * 1e6,
                gc_in_cycle=collector.in_cycle - gc_before,
            )
            messages.append(("/loop", timing))
            rec.hold(messages, start)  # written in the next exchange's silence
            self.cycles += 1
            previous_start = start
            if self.status is not None:
                elapsed = done - t0
                rate = self.cycles / elapsed if elapsed > 0 else 0.0
                self.status.update(elapsed, theta, tau_sent, rate, self.overruns)
            deadline = t0 + slot * period
            if deadline >= end - 1e-9:
                break
            if clock.now() < deadline - GC_MARGIN_S or collector.overdue:
                collector.collect()
            self._sleep_until(deadline)

    def _sleep_until(self, t_s: float) -> None:
        """``clock.sleep_until``; a real-time wait longer than STOP_CHECK_S (a slow rate)
        is taken in slices, so that a stop request ends it within one."""
        clock = self.clock
        if not clock.simulated:
            while self._stop_reason is None and t_s - clock.now() > STOP_CHECK_S:
                time.sleep(STOP_CHECK_S)
            if self._stop_reason is not None:
                return
        clock.sleep_until(t_s)

    def _read_imu(self, now: float) -> tuple[float, float]:
        """Log the samples that came since the last cycle; theta, theta_dot of the newest.

        Raises ``Fault`` if the newest is older than ``stale_periods`` periods.
        """
        r, rec = self.robot, self.recorder
        samples = r.exchange.take_imu_samples() + r.imu.pump(now)
        if samples:
            rec.hold([("/imu", _imu_message(sample)) for sample in samples], now)
        if r.imu.bad_checksums > self._imu_errors:
            n, self._imu_errors = r.imu.bad_checksums - self._imu_errors, r.imu.bad_checksums
            rec.event("warning", "serial_error/imu", f"{n} frame(s) with a bad checksum", now)
        stale_s = self.config.loop.stale_periods * self.period_s
        age_s = now - r.imu.latest_rx_s
        if r.imu.latest is None or age_s > stale_s:
            raise Fault(
                f"imu: no new sample for {age_s * 1000:.0f} ms (limit {stale_s * 1000:.0f})"
            )
        return self._mounting(r.imu.latest)

    def _check_tilt(self, theta: float, now: float) -> None:
        """Fault once |theta| has been at or beyond the limit for the grace time.

        "At the limit" takes the IMU's quantization in (TILT_SLACK_RAD): a limit set at the
        ground angle must fault a robot lying there, whatever count its reading rounds to.
        The tilt counts as over only when |theta| is back TILT_HYSTERESIS_DEG inside the
        limit: a robot lying on the ground at the limit, its reading noisy, must not keep
        restarting the grace time.
        """
        cfg = self.config.loop
        limit = math.radians(cfg.tilt_limit_deg) - TILT_SLACK_RAD
        if abs(theta) >= limit:
            if self._tilted_since is None:
                self._tilted_since = now
            elif now - self._tilted_since >= cfg.tilt_grace_s:
                raise Fault(
                    f"tilt {math.degrees(theta):+.1f} deg beyond the {cfg.tilt_limit_deg:g} deg "
                    f"limit for {cfg.tilt_grace_s:g} s"
                )
        elif abs(theta) < limit - math.radians(TILT_HYSTERESIS_DEG):
            self._tilted_since = None

    def _initial_rpms(self) -> list[int]:
        """Both wheels' velocities before the first cycle (the loop keeps the latest of each)."""
        r = self.robot
        queued = [d.queue_cycle(None, False) for d in (r.left, r.right)]
        r.exchange.run(self.config.drives.timeout_s)
        return [self._settle(d, q)[0] for d, q in zip((r.left, r.right), queued, strict=True)]

    def _settle(
        self, drive: EposDrive, queued: tuple[Pending | None, ...]
    ) -> tuple[int | None, int | None, int | None]:
        """Check a drive's transactions of this cycle; return (rpm, statusword, current_mA),
        None for what was not read."""
        write, velocity, status, current = queued
        values = []
        for pending, entry in (
            (write, None),
            (velocity, epos.VELOCITY_ACTUAL),
            (status, epos.STATUSWORD),
            (current, epos.CURRENT_ACTUAL),
        ):
            if pending is None:
                values.append(None)
                continue
            outcome = pending.outcome
            if outcome is None or isinstance(outcome, epos.TransactionFailure):
                if drive.line.lost is not None:
                    raise Fault(drive.line.lost)
                tries = len(pending.failures)
                last = pending.failures[-1] if pending.failures else "not answered"
                raise Fault(f"{drive.role}: line failure after {tries} tries: {last}")
            if not outcome.ok:
                raise Fault(
                    f"{drive.role}: drive refused a request: 0x{outcome.error_code:08X} "
                    f"{epos.abort_message(outcome.error_code)}"
                )
            values.append(entry.decode(outcome.data) if entry is not None else None)
        return values[1], values[2], values[3]

    def _shutdown(self) -> list[DriveEnd]:
        """Zero and disable both drives, each on its own (``shutdown``); log how each ended;
        put back the frame timeouts on the lines whose drives answered; stop the IMU."""
        r, d, rec = self.robot, self.config.drives, self.recorder
        step_s = step_timeout_s(d.frame_timeout_ms)

        def sent(role: str, message: dict[str, Any]) -> None:
            rec.write(f"/drive/{role}/command", message)

        drives = (r.left, r.right)
        ends = stop_drives(
            r.exchange,
            drives,
            budget_s=d.shutdown_timeout_s,
            step_timeout_s=step_s,
            write=not self.dry_run,
            log=sent,
        )
        for end in ends:
            rec.event(
                "info" if end.disabled else "error",
                f"{DRIVE_END}{end.role}",
                drive_end_message(
                    disabled=end.disabled,
                    setpoint_mA=end.setpoint_mA,
                    zeroed=end.zeroed,
                    statusword=end.statusword,
                    problem=end.problem,
                ),
            )
        for line, ms in self._frame_timeouts_ms.items():
            answered = all(
                e.disabled for e, dr in zip(ends, drives, strict=True) if dr.line is line
            )
            if line.lost is not None or not answered:
                continue
            try:
                restore_frame_timeout(r.exchange, line, ms, step_s)
            except DeviceFault as exc:
                rec.event("error", "warning", f"shutdown: {exc}")
        r.imu.close()
        return ends


def _state_message(rpm: int | None, current_mA: int | None, statusword: int | None) -> dict:
    """/drive/<role>/state: the fields read this cycle (the schema has no null values)."""
    read = {"velocity_rpm": rpm, "current_mA": current_mA, "statusword": statusword}
    return {name: value for name, value in read.items() if value is not None}


def _imu_message(s: gx1.EulerAccelRate) -> dict[str, Any]:
    return {
        "roll_rad": s.roll_rad,
        "pitch_rad": s.pitch_rad,
        "yaw_rad": s.yaw_rad,
        "accel_mps2": list(s.accel_mps2),
        "rate_rad_s": list(s.rate_rad_s),
        "timer_ticks": s.timer_ticks,
    }
