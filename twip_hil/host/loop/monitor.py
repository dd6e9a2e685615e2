"""The loop's watch on the robot: the IMU's samples (logged, their checksum errors reported,
their age checked) and the tilt."""

from __future__ import annotations

import math
from typing import Any

from protocols import gx1
from twip_hil.host.config import ImuConfig, LoopConfig
from twip_hil.host.conventions import Mounting
from twip_hil.host.loop.faults import Fault
from twip_hil.host.loop.robot import HostRobot
from twip_hil.record.messages import imu_message

TILT_HYSTERESIS_DEG = 2.0
# A robot lying exactly at the tilt limit reads, rounded to the IMU's count, up to half a
# count short of it; a reading one count more inside still counts as at the limit.
TILT_SLACK_RAD = 1.5 * gx1.ANGLE_RAD_PER_COUNT


class ImuWatch:
    """theta and theta_dot of the newest IMU sample, as the loop takes them each cycle."""

    def __init__(self, robot: HostRobot, imu: ImuConfig, stale_s: float, recorder: Any) -> None:
        self._robot = robot
        self._recorder = recorder
        self._mounting = Mounting(imu)
        self._stale_s = stale_s
        self._errors = 0  # bad checksums already reported

    def read(self, now: float) -> tuple[float, float]:
        """Log the samples that came since the last call; theta, theta_dot of the newest.

        Raises ``Fault`` if the newest is older than ``stale_s``.
        """
        r, rec = self._robot, self._recorder
        samples = r.exchange.take_imu_samples() + r.imu.pump(now)
        if samples:
            rec.hold([("/imu", imu_message(sample)) for sample in samples], now)
        if r.imu.bad_checksums > self._errors:
            n, self._errors = r.imu.bad_checksums - self._errors, r.imu.bad_checksums
            rec.event("warning", "serial_error/imu", f"{n} frame(s) with a bad checksum", now)
        stale_s = self._stale_s
        age_s = now - r.imu.latest_rx_s
        if r.imu.latest is None or age_s > stale_s:
            raise Fault(
                f"imu: no new sample for {age_s * 1000:.0f} ms (limit {stale_s * 1000:.0f})"
            )
        return self._mounting(r.imu.latest)


class TiltWatch:
    """Fault once |theta| has been at or beyond the limit for the grace time.

    "At the limit" takes the IMU's quantization in (TILT_SLACK_RAD): a limit set at the
    ground angle must fault a robot lying there, whatever count its reading rounds to.
    The tilt counts as over only when |theta| is back TILT_HYSTERESIS_DEG inside the
    limit: a robot lying on the ground at the limit, its reading noisy, must not keep
    restarting the grace time.
    """

    def __init__(self, loop: LoopConfig) -> None:
        self._limit_deg = loop.tilt_limit_deg
        self._grace_s = loop.tilt_grace_s
        self._limit_rad = math.radians(loop.tilt_limit_deg) - TILT_SLACK_RAD
        self._back_inside_rad = self._limit_rad - math.radians(TILT_HYSTERESIS_DEG)
        self._tilted_since: float | None = None

    def check(self, theta: float, now: float) -> None:
        if abs(theta) >= self._limit_rad:
            if self._tilted_since is None:
                self._tilted_since = now
            elif now - self._tilted_since >= self._grace_s:
                raise Fault(
                    f"tilt {math.degrees(theta):+.1f} deg beyond the {self._limit_deg:g} deg "
                    f"limit for {self._grace_s:g} s"
                )
        elif abs(theta) < self._back_inside_rad:
            self._tilted_since = None
