"""The run: set up, arm, loop, shut down, on an injected clock, recording it all.

The drives are enabled only once the robot is within the arming limit (``arming``): until
then the IMU is read and logged, and nothing is commanded.

Whatever ends the run (the duration, a fault, a stop request, an exception), ``run`` leaves
every drive it can reach at zero current with its power stage off (``setup.shut_down``), and
makes an unreachable drive part of the fault reason, before it returns.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
import traceback
import warnings
from collections.abc import Callable
from typing import Any

from twip_hil.clock import Clock
from twip_hil.control.guard import ControllerFault, GuardedController
from twip_hil.host.config import RunConfig
from twip_hil.host.drivers import DeviceFault, EposLine
from twip_hil.host.loop.arming import Arming
from twip_hil.host.loop.cycles import Cycles
from twip_hil.host.loop.faults import Fault, Stopped
from twip_hil.host.loop.monitor import ImuWatch
from twip_hil.host.loop.robot import HostRobot
from twip_hil.host.loop.setup import set_up, shut_down
from twip_hil.host.realtime import SlackCollector, cut_timer_slack, realtime_requested
from twip_hil.host.shutdown import DriveEnd, step_timeout_s, stop_drives
from twip_hil.host.status import StatusLine
from twip_hil.host.watchdog import HANG_GRACE_S, ControllerHung, Watchdog
from twip_hil.host.wiring import other_device_named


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
        self.status = status
        self._stop_reason: str | None = None
        self._stop_is_fault = True
        self.drive_ends: list[DriveEnd] = []
        self._frame_timeouts_ms: dict[EposLine, int] = {}
        self.collector = SlackCollector()
        self._hang_stop: tuple[float, list[DriveEnd]] | None = None  # the watchdog's stop
        stale_s = config.loop.stale_periods * (1.0 / config.loop.rate_hz)
        imu = ImuWatch(robot, config.imu, stale_s, recorder)
        parts = (config, clock, robot)
        self._arming = Arming(
            *parts, recorder, imu, self.collector, self._stopping, dry_run=dry_run, status=status
        )
        self._cycles = Cycles(
            *parts,
            self.controller,
            recorder,
            imu,
            self.collector,
            self._stopping,
            dry_run=dry_run,
            truth=truth,
            status=status,
        )

    @property
    def cycles(self) -> int:
        return self._cycles.cycles

    @property
    def overruns(self) -> int:
        return self._cycles.overruns

    def request_stop(self, reason: str, *, fault: bool = True) -> None:
        """Ask the run to end at its next step (safe from a signal handler); ``fault=False``
        makes it the run's normal end (Ctrl-C on a run without a duration)."""
        if self._stop_reason is None:
            self._stop_reason = reason
            self._stop_is_fault = fault

    def _stopping(self) -> bool:
        return self._stop_reason is not None

    # --- the run --------------------------------------------------------------------------

    def run(self) -> str | None:
        """Set up, loop, shut down. Returns the fault reason, or None if the run completed."""
        reason: str | None = None
        try:
            with other_device_named(self.robot, self.config):
                set_up(
                    self.robot,
                    self.config,
                    self.recorder,
                    self._stopping,
                    self._frame_timeouts_ms,
                    dry_run=self.dry_run,
                )
            self._loop()
        except Stopped:
            pass
        except (Fault, DeviceFault) as exc:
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
            self.drive_ends = shut_down(
                self.robot,
                self.config,
                self.recorder,
                self._frame_timeouts_ms,
                dry_run=self.dry_run,
            )
        reason = self._end_reason(reason)
        self._log_end(reason)
        if self.status is not None:
            self.status.close()
        return reason

    def _end_reason(self, reason: str | None) -> str | None:
        """The run's fault reason: what ended it (a stop asked as a fault included), and
        each drive left unreachable that may hold a current."""
        if reason is None and self._stop_reason is not None and self._stop_is_fault:
            reason = self._stop_reason
        # A drive never enabled holds no current: its line's failure is said already.
        unreachable = [e.reason() for e in self.drive_ends if not e.disabled and e.ever_enabled]
        if unreachable:
            reason = "; ".join([reason, *unreachable] if reason else unreachable)
        return reason

    def _log_end(self, reason: str | None) -> None:
        if reason is not None:
            self.recorder.event("error", "fault", reason)
        elif self._stop_reason is not None:
            self.recorder.event(
                "info", "state", f"run {self._stop_reason} after {self.cycles} cycles"
            )
        else:
            self.recorder.event("info", "state", f"run completed: {self.cycles} cycles")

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
            self._arming.wait()
            if not self.clock.simulated:
                watchdog = Watchdog(self._stop_hung, self._exit_stuck)
                self._cycles.watchdog = stack.enter_context(watchdog.running())
            self.controller.reset()
            self._cycles.run()

    # --- a controller that hangs ----------------------------------------------------------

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
        self._hang_stop = (time.monotonic() - self._cycles.call_deadline_s, ends)
