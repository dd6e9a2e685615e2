"""A fallen robot ends the run on the tilt fault, checked on the device side.

The emulated robot here has a noise-free IMU, so that it reads the ground as another robot's
3DM-GX1 does: a steady count, up to half a count short of the ground angle (360/65536 deg a
count), and its motors are too weak to hold it, so that it falls once enabled and stays down.
After each run a fresh client asks each drive for its statusword and current.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import pytest

from fakes.robot import EmulatedRobot
from protocols import epos, gx1
from twip_hil.clock import SimClock
from twip_hil.control.model import GROUND_DEG, rk4_step
from twip_hil.host import config as configuration
from twip_hil.host.drivers import EposLine, Exchange, open_port
from twip_hil.host.run import RunResult, execute
from twip_hil.host.shutdown import DISABLED_STATES
from twip_hil.record.logread import read_log

pytestmark = pytest.mark.timeout(60)

WEAK_MOTORS = {"motor_torque_limit_Nm": 0.05}  # ~0.1 N m against m g l sin(theta) of ~1 N m


class Witness:
    """What an emulated drive was told: each current setpoint written to it, and each state
    it was in after a write (the host's bytes as the device took them)."""

    def __init__(self, drive) -> None:
        self.setpoints_mA: list[int] = []
        self.states = [drive.state]
        write = drive.write_object

        def witnessed(index: int, subindex: int, data: bytes, now: float):
            response = write(index, subindex, data, now)
            if (index, subindex) == (epos.CURRENT_SETTING.index, 0) and response.ok:
                self.setpoints_mA.append(epos.CURRENT_SETTING.decode(data))
            self.states.append(drive.state)
            return response

        drive.write_object = witnessed


def ask_drive(path: str, clock: SimClock) -> tuple[epos.DriveState, int, int]:
    """(state, current setpoint mA, actual current mA), asked with a fresh client."""
    port = open_port(path, 115200, "probe")
    try:
        line = EposLine(port, "probe")
        exchange = Exchange(clock, [line])
        statusword, setting, actual = (
            entry.decode(exchange.call(line, entry.read(0), 0.5).data)
            for entry in (epos.STATUSWORD, epos.CURRENT_SETTING, epos.CURRENT_ACTUAL)
        )
    finally:
        port.close()
    return epos.decode_statusword(statusword), setting, actual


def run_robot(
    tmp_path: Path,
    settings: dict,
    *,
    theta0_deg: float,
    ground_deg: float = GROUND_DEG,
    before=None,
) -> tuple[RunResult, dict[str, Witness], dict[str, tuple[epos.DriveState, int, int]], float]:
    """A run on the simulated clock against a noise-free emulated robot held at
    ``theta0_deg`` until a drive is enabled; ``before(robot)`` may script its world. Returns
    the result, each drive's witness, each drive as a fresh client finds it after the run,
    and the plant's final inclination in degrees."""
    clock = SimClock()
    sections = {"loop": {}, "imu": {"mode": "poll"}} | settings
    cfg = configuration.load(None, sections)
    robot = EmulatedRobot(
        functools.partial(rk4_step, cfg.params),
        clock,
        theta0_rad=math.radians(theta0_deg),
        imu_noise=False,
        hold=True,
        ground_theta_rad=math.radians(ground_deg),
    )
    clock.add_quiet_probe(robot.reactor.quiet)
    witnesses = {"left": Witness(robot.left), "right": Witness(robot.right)}
    if before is not None:
        before(robot)
    with robot:
        result = execute(cfg, clock, robot.ports, tmp_path / "run.mcap", {})
        ends = {role: ask_drive(robot.ports[role], clock) for role in ("left", "right")}
    return result, witnesses, ends, math.degrees(robot.world.snapshot().theta_rad)


def assert_off_at_zero(ends: dict[str, tuple[epos.DriveState, int, int]]) -> None:
    for role, (state, setting_mA, actual_mA) in ends.items():
        assert state in DISABLED_STATES and setting_mA == 0 and actual_mA == 0, (role, ends)


def counts(deg: float) -> int:
    return gx1.quantize(math.radians(deg), gx1.ANGLE_RAD_PER_COUNT)


# --- a fallen robot ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("ground_deg", "limit_deg", "reads"),
    [
        (100.0, 100.0, 18204),  # 99.9976 deg: half a count short of a limit at the ground
        (99.992, 100.0, 18203),  # 99.9921 deg: a count and a half short
        (100.0, None, 18204),  # the default limit, well inside the ground
    ],
)
def test_a_robot_lying_on_the_ground_ends_on_the_tilt_fault(
    tmp_path: Path, ground_deg: float, limit_deg: float | None, reads: int
):
    assert counts(ground_deg) == reads
    loop = {"duration_s": 5.0} | ({"tilt_limit_deg": limit_deg} if limit_deg else {})
    result, witnesses, ends, theta_deg = run_robot(
        tmp_path, {"loop": loop, "params": WEAK_MOTORS}, theta0_deg=20.0, ground_deg=ground_deg
    )
    limit = limit_deg or configuration.LoopConfig.tilt_limit_deg
    assert result.exit_code == 1
    assert f"beyond the {limit:g} deg limit for 0.5 s" in result.reason, result.reason
    assert theta_deg == pytest.approx(ground_deg)  # it lay on the ground to the end
    pitch = {m["pitch_rad"] for _, m in read_log(result.log_path).messages("/imu")}
    assert round(max(pitch) / gx1.ANGLE_RAD_PER_COUNT) == reads  # never read beyond it
    for witness in witnesses.values():
        assert any(witness.setpoints_mA)  # it was driven, then stopped
    assert_off_at_zero(ends)
