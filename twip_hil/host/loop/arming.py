"""The wait to arm: the drives are enabled only once the robot is within the arming limit,
so that a robot lying on the ground is never swung up at full torque."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from twip_hil.clock import Clock
from twip_hil.host.config import RunConfig
from twip_hil.host.loop.deadlines import sleep_until
from twip_hil.host.loop.faults import Fault, Stopped
from twip_hil.host.loop.monitor import ImuWatch
from twip_hil.host.loop.robot import HostRobot
from twip_hil.host.realtime import SlackCollector
from twip_hil.host.shutdown import step_timeout_s
from twip_hil.host.status import StatusLine


class Arming:
    """Waits, a period at a time, until |theta| is at or below ``arm_below_deg``, then
    enables the drives (not in a dry run). The IMU is read and logged meanwhile, its
    silence a fault as in the loop; past ``arm_timeout_s`` the run ends on a fault, nothing
    commanded."""

    def __init__(
        self,
        config: RunConfig,
        clock: Clock,
        robot: HostRobot,
        recorder: Any,
        imu: ImuWatch,
        collector: SlackCollector,
        stopping: Callable[[], bool],
        *,
        dry_run: bool,
        status: StatusLine | None,
    ) -> None:
        self._config, self._clock, self._robot = config, clock, robot
        self._recorder, self._imu, self._collector = recorder, imu, collector
        self._stopping, self._dry_run, self._status = stopping, dry_run, status
        self._period_s = 1.0 / config.loop.rate_hz

    def _check_stop(self) -> None:
        if self._stopping():
            raise Stopped

    def wait(self) -> None:
        """Until armed (and the drives enabled); ``Fault`` past the timeout, ``Stopped`` on
        a stop request."""
        cfg, clock, rec = self._config.loop, self._clock, self._recorder
        limit_deg, timeout_s = cfg.arm_below_deg, cfg.arm_timeout_s
        t0 = deadline = clock.now()
        theta = self._sample(t0)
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
            if self._status is not None:
                self._status.waiting(waited_s, theta, limit_deg)
            deadline = max(deadline + self._period_s, clock.now())
            self._collector.collect()
            sleep_until(clock, deadline, self._stopping)
            self._check_stop()
            theta = self._sample(clock.now())
        rec.event(
            "info",
            "state",
            f"armed: theta {math.degrees(theta):+.1f} deg after {clock.now() - t0:.2f} s"
            + ("; dry run: the drives stay off" if self._dry_run else ": enabling the drives"),
        )
        if not self._dry_run:
            self._enable_drives()

    def _enable_drives(self) -> None:
        r = self._robot
        for drive in (r.left, r.right):
            self._check_stop()
            statusword = drive.enable(r.exchange)
            self._recorder.event(
                "info",
                "state",
                f"{drive.role}: current mode enabled, statusword 0x{statusword:04X}",
            )

    def _sample(self, now: float) -> float:
        """theta while waiting to arm (``ImuWatch.read``), with the next poll asked for; on
        a simulated clock its reply is awaited, as in the loop, before time moves on."""
        r, d = self._robot, self._config.drives
        theta, _ = self._imu.read(now)
        if r.imu.mode == "poll":
            r.imu.poll(now, give_up_s=0.5 * self._period_s)
            if self._clock.simulated:
                r.exchange.run(
                    d.timeout_s,
                    imu_reply_within_s=self._config.imu.timeout_s,
                    quiet_after_s=step_timeout_s(d.frame_timeout_ms),
                )
        self._recorder.write_held()
        return theta
