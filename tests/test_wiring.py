"""Wrong wiring is refused, checked from the device side.

Lines swapped between the imu, left and right roles (USB serial numbering changes between
boots), or a gateway's node ids swapped in the config: the run ends with exit status 1 and
one line naming the likely swap, before the robot falls, and every emulated drive ends
disabled at 0 mA. A correctly wired robot is never refused: many starting angles, pushes,
IMU noise (seeds), both controllers. Closed-loop runs are in-process on the simulated clock;
one runs `twip-hil run` against `twip-hil emulate` in another process.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from test_safe_stop import ask_drive, setpoint_mA, start_emulator, stop_emulator

from protocols import epos
from twip_hil.clock import SimClock
from twip_hil.control.model import TwipParams, rk4_step
from twip_hil.errors import UsageError
from twip_hil.host import config as configuration
from twip_hil.host import emulated
from twip_hil.host import run as running
from twip_hil.host.drivers import DeviceFault, EposLine, NoAnswer, open_port
from twip_hil.host.run import execute
from twip_hil.host.shutdown import DISABLED_STATES
from twip_hil.host.wiring import ResponseCheck, other_device_named
from twip_hil.record.logread import read_log
from twip_hil.record.metadata import RunMetadata

pytestmark = pytest.mark.timeout(120)

TWIP = [sys.executable, "-m", "twip_hil"]
SWAP_HINT = "(twip-hil probe lists what each port holds)"


def run_wired(
    tmp_path: Path,
    *,
    swap: tuple[str, str] | None = None,
    theta0_deg: float = 10.0,
    gateway: bool = False,
    drives: dict | None = None,
    robot_drives: dict | None = None,
    controller: str = "hinf",
    push: tuple[float, float, float] | None = None,
    seed: int = 0,
    duration_s: float = 1.5,
    faults: tuple[str, ...] = (),
):
    """An in-process sim-clock run with the roles ``swap`` exchanged between their lines; the
    host configured with ``drives``, the emulated robot wired as ``robot_drives`` says."""
    clock = SimClock()
    settings = {
        "loop": {"duration_s": duration_s, "controller": controller},
        "imu": {"mode": "poll"},
        "drives": drives or {},
    }
    cfg = configuration.load(None, settings)
    options = emulated.EmulatedOptions(
        theta0_deg=theta0_deg, gateway=gateway, seed=seed, faults=faults
    )
    wired = configuration.DrivesConfig(**(robot_drives or {}))
    robot = emulated.build(
        options, cfg.params, clock, baud_imu=38400, baud_drives=115200, drives=wired
    )
    if push is not None:
        robot.world.schedule_push(*push)
    with robot:
        ports = dict(robot.ports)
        if swap is not None:
            a, b = swap
            ports[a], ports[b] = ports[b], ports[a]
        result = execute(
            cfg,
            clock,
            ports,
            tmp_path / "run.mcap",
            RunMetadata(rate_hz=100.0),
            truth=emulated.truth_source(robot),
        )
    return result, robot, clock


def assert_drives_off_at_zero(robot, clock) -> None:
    """Device side: each emulated drive's power stage off and its setpoint 0 mA."""
    for drive in (robot.left, robot.right):
        assert drive.state in DISABLED_STATES, drive.state
        assert setpoint_mA(drive, clock.now()) == 0


def max_tilt_deg(log: Path) -> float:
    truth = read_log(log, topics=frozenset({"/plant/truth"})).messages("/plant/truth")
    return max(abs(math.degrees(m["theta_rad"])) for _, m in truth)


# Both emulated drives at node id 1, the factory default: the ids cannot tell them apart, so
# only the first cycles' response can.
SAME_NODE_IDS = {"right_node": configuration.LEFT_NODE_ID}


# --- set-up ---------------------------------------------------------------------------------


def test_swapped_drive_lines_are_refused_by_their_node_ids(tmp_path: Path):
    result, robot, clock = run_wired(tmp_path, swap=("left", "right"))
    assert result.exit_code == 1
    reason = result.reason
    assert "\n" not in reason and reason.endswith(SWAP_HINT), reason
    assert f"left: {robot.ports['right']} holds drive node 2" in reason
    assert f"right: {robot.ports['left']} node 1" in reason
    assert "are the left and right lines swapped?" in reason
    assert_drives_off_at_zero(robot, clock)
    # Refused before either drive was enabled: no setpoint ever went out.
    log = read_log(result.log_path)
    assert not log.messages("/control")
    assert all(
        m == {"current_mA": 0, "controlword": 6}
        for role in ("left", "right")
        for _, m in log.messages(f"/drive/{role}/command")
    )


def test_node_ids_that_cannot_tell_the_drives_apart_pass(tmp_path: Path):
    result, robot, clock = run_wired(tmp_path, robot_drives=SAME_NODE_IDS)
    assert result.reason is None
    events = read_log(result.log_path).messages("/events")
    assert any(
        "left line node 1, right line node 1: the same id" in m["message"] for _, m in events
    )
    assert_drives_off_at_zero(robot, clock)


@pytest.mark.parametrize("drive", ["left", "right"])
def test_an_imu_line_holding_a_drive_is_named(tmp_path: Path, drive: str):
    result, robot, clock = run_wired(tmp_path, swap=("imu", drive))
    assert result.exit_code == 1
    assert result.reason == (
        f"imu: {robot.ports[drive]} answers as an EPOS drive, not a 3DM-GX1: are the imu and "
        f"{drive} lines swapped? {SWAP_HINT}"
    )
    assert_drives_off_at_zero(robot, clock)


def test_a_drive_line_holding_the_imu_is_named(tmp_path: Path):
    """A drive that does not answer: its line is asked as a 3DM-GX1, at the IMU's baud, and
    put back at the drives' baud (the shutdown still speaks EPOS on it)."""
    clock = SimClock()
    cfg = configuration.load(None, {})
    options = emulated.EmulatedOptions()
    robot = emulated.build(options, cfg.params, clock, baud_imu=38400, baud_drives=115200)
    with robot:
        port = open_port(robot.ports["imu"], cfg.drives.baud, "left")
        try:
            host = SimpleNamespace(exchange=SimpleNamespace(lines=[EposLine(port, "left")]))
            with pytest.raises(DeviceFault) as raised, other_device_named(host, cfg):
                raise NoAnswer("left", "left: ReadObject 0x2005-00 failed after 3 tries")
            assert port.baudrate == cfg.drives.baud
        finally:
            port.close()
    assert str(raised.value) == (
        f"left: {robot.ports['imu']} answers as a 3DM-GX1, not an EPOS drive: are the imu and "
        f"left lines swapped? {SWAP_HINT}"
    )


def test_a_silent_line_keeps_its_own_reason(tmp_path: Path):
    result, robot, clock = run_wired(tmp_path, faults=("imu:disconnect=0",))
    assert result.reason.startswith("imu: no answer to the firmware query"), result.reason
    assert_drives_off_at_zero(robot, clock)


# --- the first cycles -----------------------------------------------------------------------


@pytest.mark.parametrize("theta0_deg", [0.0, 10.0, -30.0, 76.0])
@pytest.mark.parametrize("controller", ["hinf", "lqr"])
def test_swapped_drive_lines_with_equal_node_ids_are_refused_before_a_fall(
    tmp_path: Path, theta0_deg: float, controller: str
):
    result, robot, clock = run_wired(
        tmp_path,
        swap=("left", "right"),
        robot_drives=SAME_NODE_IDS,
        theta0_deg=theta0_deg,
        controller=controller,
    )
    assert result.exit_code == 1
    assert result.reason.startswith(
        "wiring: the wheels and the pendulum answer torque the reversed"
    )
    assert "are the left and right drives swapped (their lines, or behind a gateway" in (
        result.reason
    )
    assert result.reason.endswith(SWAP_HINT) and "\n" not in result.reason
    assert max_tilt_deg(result.log_path) < 90.0  # the ground is at 100 degrees
    assert_drives_off_at_zero(robot, clock)


@pytest.mark.parametrize("theta0_deg", [3.0, -76.0])
def test_swapped_gateway_node_ids_are_refused(tmp_path: Path, theta0_deg: float):
    result, robot, clock = run_wired(
        tmp_path, gateway=True, drives={"left_node": 2, "right_node": 1}, theta0_deg=theta0_deg
    )
    assert result.exit_code == 1
    assert "behind a gateway [drives] left_node and right_node)" in result.reason, result.reason
    assert max_tilt_deg(result.log_path) < 90.0
    assert_drives_off_at_zero(robot, clock)


CORRECT = [
    {"theta0_deg": 0.0},
    {"theta0_deg": 0.5, "seed": 3},
    {"theta0_deg": -3.0, "seed": 7},
    {"theta0_deg": 20.0, "controller": "lqr"},
    {"theta0_deg": 76.0},
    {"theta0_deg": -76.0, "controller": "lqr"},
    {"theta0_deg": 0.0, "push": (0.3, 10.3, 0.2)},  # the paper's fig. 4 push
    {"theta0_deg": 0.0, "push": (1.0, -10.0, 0.05), "controller": "lqr"},
    {"theta0_deg": 2.0, "push": (0.02, 5.0, 0.5), "seed": 11},
]


@pytest.mark.parametrize("case", CORRECT, ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()))
def test_a_correctly_wired_robot_is_never_refused(tmp_path: Path, case):
    result, robot, clock = run_wired(tmp_path, robot_drives=SAME_NODE_IDS, **case)
    assert result.reason is None, result.reason
    assert_drives_off_at_zero(robot, clock)


def test_the_gateway_with_its_configured_node_ids_runs(tmp_path: Path):
    result, robot, clock = run_wired(tmp_path, gateway=True, theta0_deg=-10.0)
    assert result.reason is None, result.reason
    assert_drives_off_at_zero(robot, clock)


# --- the configured wiring reaches the emulated robot ---------------------------------------


def run_configured(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, drives: dict, **options):
    """``run`` in-process on the simulated clock against the emulated robot, ``[drives]`` set
    as ``drives`` says and nothing else told the robot: the result, the robot ``run`` built
    and the wheel torque (N m) each of its drives applied at every plant step."""
    built: list = []
    torques: dict[str, list[float]] = {"left": [], "right": []}
    build = emulated.build

    def spy(*args, **kwargs):
        robot = build(*args, **kwargs)
        built.append(robot)
        for role, drive in (("left", robot.left), ("right", robot.right)):
            applied = drive.torque_Nm  # what the world calls once per step
            drive.torque_Nm = lambda *a, applied=applied, role=role: _kept(
                torques[role], applied(*a)
            )
        return robot

    monkeypatch.setattr(emulated, "build", spy)
    settings = {"loop": {"duration_s": 1.0}, "imu": {"mode": "poll"}, "drives": drives}
    result = running.run(
        configuration.load(None, settings),
        tmp_path / "run.mcap",
        command_line="test",
        clock="sim",
        emulated_robot=emulated.EmulatedOptions(theta0_deg=5.0, **options),
    )
    (robot,) = built
    return result, robot, torques


def _kept(kept: list[float], value: float) -> float:
    kept.append(value)
    return value


@pytest.mark.parametrize("polarities", [(1, -1), (-1, 1), (1, 1), (-1, -1)])
def test_the_configured_polarities_wire_the_emulated_drives(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, polarities: tuple[int, int]
):
    """Whatever ``[drives] left_polarity``/``right_polarity`` say, the emulated motors are
    mounted that way: each drive turns its wheel with half of the host's torque, the same
    way as the other, and the robot balances from 5 degrees."""
    drives = {"left_polarity": polarities[0], "right_polarity": polarities[1]}
    result, robot, torques = run_configured(tmp_path, monkeypatch, drives)
    assert result.reason is None, result.reason
    assert (robot.left.polarity, robot.right.polarity) == polarities
    left, right = torques["left"], torques["right"]
    assert len(left) == len(right) > 900 and max(map(abs, left)) > 0.01
    assert left == pytest.approx(right, abs=1e-9)
    truth = read_log(result.log_path).messages("/plant/truth")
    assert abs(math.degrees(truth[-1][1]["theta_rad"])) < 2.0


@pytest.mark.parametrize("gateway", [False, True])
def test_the_configured_node_ids_are_the_emulated_drives(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, gateway: bool
):
    """The emulated drives answer to ``[drives] left_node``/``right_node``: behind a gateway
    they are reached by them, on lines of their own they read them back at set-up."""
    result, robot, _ = run_configured(
        tmp_path, monkeypatch, {"left_node": 7, "right_node": 3}, gateway=gateway
    )
    assert result.reason is None, result.reason
    assert (robot.left.node_id, robot.right.node_id) == (7, 3)
    events = [m["message"] for _, m in read_log(result.log_path).messages("/events")]
    found = (
        "drives: behind a gateway, left node 7, right node 3"
        if gateway
        else "drives: left line node 7, right line node 3"
    )
    assert any(found in message for message in events), events


def test_one_node_id_for_both_drives_behind_a_gateway_is_refused_before_a_port_opens():
    options = emulated.EmulatedOptions(gateway=True)
    same = configuration.DrivesConfig(right_node=configuration.LEFT_NODE_ID)
    with pytest.raises(UsageError, match="each drive needs its own node id"):
        emulated.build(
            options, TwipParams(), SimClock(), baud_imu=38400, baud_drives=115200, drives=same
        )


# --- the check alone, on the model ----------------------------------------------------------


def readings(reversed_: bool, push_Nm: float = 0.0, cycles: int = 40):
    """(t, theta, theta_dot, phi_dot) of the model under a torque like a controller's, with
    the wheels read as they turn or (``reversed_``) negated, as swapped lines read them."""
    p = TwipParams()
    state = (0.0, math.radians(8.0), 0.0, 0.0)
    out = []
    for k in range(cycles):
        t = 0.01 * k
        phi_dot = -state[2] if reversed_ else state[2]
        out.append((t, state[1], state[3], phi_dot))
        tau = 30.0 * state[1] + 3.0 * state[3]
        tau = -tau if reversed_ else tau
        for _ in range(10):
            state = rk4_step(p, state, max(-8.0, min(8.0, tau)), push_Nm, 0.001)
    return out


@pytest.mark.parametrize("push_Nm", [0.0, 4.0, -4.0])
def test_the_check_takes_the_model_sign_and_refuses_the_reversed_one(push_Nm: float):
    for reversed_, wanted in ((False, 1), (True, -1)):
        check = ResponseCheck(TwipParams())
        reasons = [check.observe(*r) for r in readings(reversed_, push_Nm)]
        assert check.decided == wanted, (reversed_, check.log_odds())
        assert any(reasons) == reversed_


def test_the_check_waits_for_evidence():
    """A robot at rest (nothing new read) or readings that repeat decide nothing."""
    check = ResponseCheck(TwipParams())
    for k in range(100):
        assert check.observe(0.01 * k, 0.0, 0.0, 0.0) is None
    assert check.decided is None and check.intervals == 0


# --- the command line -----------------------------------------------------------------------


def test_run_against_emulate_with_swapped_lines_exits_1_with_one_line(tmp_path: Path):
    proc, ports = start_emulator()
    try:
        swapped = {"imu": ports["imu"], "left": ports["right"], "right": ports["left"]}
        args = [f"--port={role}={path}" for role, path in swapped.items()]
        out = subprocess.run(
            [*TWIP, "run", *args, "--duration", "2", "--log", str(tmp_path / "run.mcap")],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 1, out.stderr
        (line,) = out.stderr.strip().splitlines()
        assert "are the left and right lines swapped?" in line and SWAP_HINT in line
        assert "Traceback" not in out.stderr
        for role in ("left", "right"):
            statusword, held = ask_drive(ports[role])
            assert epos.decode_statusword(statusword) in DISABLED_STATES
            assert held == 0
    finally:
        stop_emulator(proc)
