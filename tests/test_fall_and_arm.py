"""Safe to start, safe to fall, checked on the device side: a robot beyond the arming limit
is never enabled nor given a current, and a fallen robot ends the run on the tilt fault.

The emulated robot here has a noise-free IMU, so that it reads the ground as another robot's
3DM-GX1 does: a steady count, up to half a count short of the ground angle (360/65536 deg a
count). Each drive's witness keeps what the drive was told; after each run a fresh client
asks each drive for its statusword and current.
"""

from __future__ import annotations

import functools
import io
import math
import subprocess
import sys
from pathlib import Path

import pytest

from fakes.faults import parse_fault
from fakes.robot import EmulatedRobot
from protocols import epos, gx1
from twip_hil.clock import SimClock
from twip_hil.control.model import GROUND_DEG, rk4_step
from twip_hil.host import config as configuration
from twip_hil.host import emulated
from twip_hil.host.drivers import EposLine, Exchange, open_port
from twip_hil.host.run import RunResult, execute
from twip_hil.host.shutdown import DISABLED_STATES
from twip_hil.host.status import StatusLine
from twip_hil.record.logread import read_log
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.summary import summarize

pytestmark = pytest.mark.timeout(60)

WEAK_MOTORS = {"motor_torque_limit_Nm": 0.05}  # ~0.1 N m against m g l sin(theta) of ~1 N m


class Witness:
    """What an emulated drive was told: (time, mA) of each current setpoint written to it,
    and (time, state) after each write (the host's bytes as the device took them)."""

    def __init__(self, drive) -> None:
        self.setpoints_mA: list[tuple[float, int]] = []
        self.states: list[tuple[float, epos.DriveState]] = []
        write = drive.write_object

        def witnessed(index: int, subindex: int, data: bytes, now: float):
            response = write(index, subindex, data, now)
            if (index, subindex) == (epos.CURRENT_SETTING.index, 0) and response.ok:
                self.setpoints_mA.append((now, epos.CURRENT_SETTING.decode(data)))
            self.states.append((now, drive.state))
            return response

        drive.write_object = witnessed

    def first_enabled_s(self) -> float | None:
        enabled = [t for t, state in self.states if state is epos.DriveState.OPERATION_ENABLED]
        return enabled[0] if enabled else None

    def first_current_s(self) -> float | None:
        driven = [t for t, mA in self.setpoints_mA if mA != 0]
        return driven[0] if driven else None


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
    dry_run: bool = False,
    faults: tuple[str, ...] = (),
) -> tuple[RunResult, dict[str, Witness], dict[str, tuple[epos.DriveState, int, int]], float]:
    """A run on the simulated clock against a noise-free emulated robot held at
    ``theta0_deg`` until a drive is enabled, with ``faults`` (the --fault grammar);
    ``before(robot)`` may script its world. Returns
    the result, each drive's witness, each drive as a fresh client finds it after the run,
    and the plant's final inclination in degrees."""
    clock = SimClock()
    sections = {"loop": {}, "imu": {"mode": "poll"}} | settings
    cfg = configuration.load(None, sections)
    robot = EmulatedRobot(
        functools.partial(rk4_step, cfg.params),
        clock,
        wiring=emulated.wiring(cfg.drives),
        theta0_rad=math.radians(theta0_deg),
        imu_noise=False,
        hold=True,
        ground_theta_rad=math.radians(ground_deg),
        faults=[parse_fault(spec) for spec in faults],
    )
    clock.add_quiet_probe(robot.reactor.quiet)
    witnesses = {"left": Witness(robot.left), "right": Witness(robot.right)}
    if before is not None:
        before(robot)
    with robot:
        truth = emulated.truth_source(robot)
        log = tmp_path / "run.mcap"
        result = execute(cfg, clock, robot.ports, log, RunMetadata(), dry_run=dry_run, truth=truth)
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
        assert witness.first_current_s() is not None  # it was driven, then stopped
    assert_off_at_zero(ends)


# --- arming --------------------------------------------------------------------------------


def events(log: Path) -> list[tuple[float, str]]:
    return [(t, m["message"]) for t, m in read_log(log).messages("/events")]


@pytest.mark.parametrize("dry_run", [False, True])
def test_a_robot_beyond_the_arming_limit_is_never_enabled(tmp_path: Path, dry_run: bool):
    loop = {"duration_s": 5.0, "arm_timeout_s": 0.5}
    result, witnesses, ends, theta_deg = run_robot(
        tmp_path, {"loop": loop}, theta0_deg=85.0, dry_run=dry_run
    )
    assert result.exit_code == 1
    assert result.reason == (
        "not armed: |theta| stayed above 80 deg for 0.5 s (theta +85.0 deg); no drive was enabled"
    )
    for witness in witnesses.values():
        assert witness.first_enabled_s() is None and witness.first_current_s() is None
    assert_off_at_zero(ends)
    assert theta_deg == pytest.approx(85.0)  # held, as by a hand, until a drive is enabled
    log = read_log(result.log_path)
    assert 45 <= log.counts["/imu"] <= 52  # read and logged all along the 0.5 s
    assert "/control" not in log.counts and "/loop" not in log.counts
    said = [message for _, message in events(result.log_path)]
    assert any(m.startswith("state: arming: theta +85.0 deg; the drives stay off") for m in said)
    assert not any(m.startswith("state: armed") for m in said)


def test_a_silent_imu_while_waiting_to_arm_is_a_fault(tmp_path: Path):
    result, witnesses, ends, _ = run_robot(
        tmp_path, {"loop": {"duration_s": 5.0}}, theta0_deg=85.0, faults=("imu:silent@0.2",)
    )
    assert result.exit_code == 1 and result.reason.startswith("imu: no new sample"), result.reason
    assert all(w.first_enabled_s() is None for w in witnesses.values())
    assert_off_at_zero(ends)


def lifted_at_1_s(robot: EmulatedRobot) -> None:
    """A hand holds the robot at its start, lets go at 1 s and pushes it up for 0.25 s: the
    pendulum swings back through 80 deg at about 1.23 s, drives off or not."""
    world = robot.world
    world.hold_until(lambda: world.snapshot().t_s >= 1.0)
    world.schedule_push(1.0, 7.0, 0.25)


def test_the_drives_are_enabled_once_armed_and_the_duration_counts_from_there(tmp_path: Path):
    result, witnesses, ends, _ = run_robot(
        tmp_path, {"loop": {"duration_s": 3.0}}, theta0_deg=90.0, before=lifted_at_1_s
    )
    assert result.exit_code == 0, result.reason
    (armed_s, armed), *_ = [(t, m) for t, m in events(result.log_path) if "armed:" in m]
    assert armed.startswith("state: armed: theta +7") and armed.endswith("enabling the drives")
    assert 1.2 < armed_s < 1.3
    log = read_log(result.log_path)
    truth = [(t, m["theta_rad"]) for t, m in log.messages("/plant/truth")]
    assert abs(truth[0][1]) <= math.radians(80.0) and truth[0][0] >= armed_s
    for witness in witnesses.values():  # nothing before the arming, the run after it
        assert witness.first_enabled_s() >= armed_s and witness.first_current_s() >= armed_s
    summary = summarize(result.log_path)
    assert (summary["cycles"], summary["duration_s"]) == (300, 3.0)
    assert summary["theta_deg"]["initial"] <= 80.0
    assert_off_at_zero(ends)


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_status_line_says_what_the_run_waits_for():
    stream = Tty()
    status = StatusLine(stream, interval_s=0.0)
    status.waiting(1.5, math.radians(90.0), 80.0)
    waiting = stream.getvalue()
    assert waiting == "\r t    1.50 s  theta  +90.00 deg  waiting to arm at |theta| <= 80 deg  "
    status.update(0.01, 0.1, 0.5, 100.0, 0)
    assert len(stream.getvalue()) - len(waiting) >= len(waiting)  # the run's line covers it


def test_the_status_line_writes_to_stderr_as_it_is_when_made(monkeypatch: pytest.MonkeyPatch):
    """Not to the stderr of when its module was imported, which a test runner's capture (or
    an embedding program) may have closed since."""
    stream = Tty()
    monkeypatch.setattr(sys, "stderr", stream)
    status = StatusLine(interval_s=0.0)
    status.update(0.01, 0.1, 0.5, 100.0, 0)
    assert stream.getvalue().startswith("\r t    0.01 s")


def test_run_on_a_robot_beyond_the_arming_limit_exits_1_with_one_line(tmp_path: Path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[loop]\narm_timeout_s = 0.3\n")
    log = tmp_path / "run.mcap"
    args = ("--clock", "sim", "--theta0", "90", "--config", str(cfg), "--log", str(log))
    out = subprocess.run(
        [sys.executable, "-m", "twip_hil", "run", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 1
    (line,) = out.stderr.splitlines()  # the noisy reading: +90.0 deg give or take 0.1
    assert line.startswith("twip-hil run: not armed: |theta| stayed above 80 deg for 0.3 s")
    assert line.endswith("deg); no drive was enabled")
    assert "drives end:    left disabled (0 mA), right disabled (0 mA)" in out.stdout
