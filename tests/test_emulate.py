"""The emulated robot's assembly, and ``twip-hil emulate`` as a subprocess over real ptys."""

import json
import math
import os
import selectors
import signal
import subprocess
import sys
import time

import pytest
import serial

from fakes.faults import LineFaults, parse_fault
from fakes.robot import EmulatedRobot
from protocols import epos, gx1
from protocols.epos import Controlword, DriveState
from twip_hil.clock import SimClock
from twip_hil.host import emulated

pytestmark = pytest.mark.timeout(30)

GYRO_STABILIZED_VECTORS = b"\x02"  # 3DM-GX1 polled command; a 23-byte reply
EPOS_READ_OBJECT = b"\x10"  # EPOS opcode; the drive acknowledges with 'O'
WIRING = emulated.wiring(emulated.DEFAULT_DRIVES)  # as ``run`` wires it by default


def falling_step(state, tau_Nm, tau_push_Nm, dt_s):
    """A stand-in plant (the model has its own tests): an inverted pendulum."""
    phi, theta, phi_dot, theta_dot = state
    theta_dot += (20.0 * math.sin(theta) - 5.0 * (tau_Nm - tau_push_Nm)) * dt_s
    phi_dot += 10.0 * tau_Nm * dt_s
    return (phi + phi_dot * dt_s, theta + theta_dot * dt_s, phi_dot, theta_dot)


def open_fds():
    return len(os.listdir("/proc/self/fd"))


def exchange(path, baud, request, reply_len):
    with serial.Serial(path, baud, timeout=2.0) as host:
        host.write(request)
        return host.read(reply_len)


# --- the robot in-process, on a simulated clock --------------------------------------------


def test_robot_serves_three_lines_and_releases_them(hold_ptys):
    clock = SimClock()
    robot = EmulatedRobot(falling_step, clock, wiring=WIRING, theta0_rad=0.1, seed=3)
    ports = robot.ports
    hold_ptys(ports.values())  # the paths can be gone, not another test's pty
    assert list(ports) == ["imu", "left", "right"]
    assert len(set(ports.values())) == 3
    with robot:
        clock.sleep_until(0.05)
        assert robot.world.snapshot().theta_rad > 0.1  # falling forward
        reply = exchange(ports["imu"], 38400, GYRO_STABILIZED_VECTORS, 23)
        assert len(reply) == 23 and reply[:1] == GYRO_STABILIZED_VECTORS
        for role in ("left", "right"):
            assert exchange(ports[role], 115200, EPOS_READ_OBJECT, 1) == b"O"
    robot.stop()
    assert robot.error is None
    assert not any(os.path.exists(path) for path in ports.values())


def test_gateway_robot_has_one_drive_line():
    with EmulatedRobot(falling_step, SimClock(), wiring=WIRING, gateway=True) as robot:
        assert list(robot.ports) == ["imu", "drives"]
        assert exchange(robot.ports["drives"], 115200, EPOS_READ_OBJECT, 1) == b"O"


def test_faults_land_on_their_lines_and_devices():
    clock = SimClock()
    faults = [
        parse_fault("drives:drop=0.5,overcurrent@2s"),
        parse_fault("left:latency=1ms"),
        parse_fault("right:fault=overcurrent@1s"),
        parse_fault("imu:corrupt=1e-3"),
        parse_fault("drives:respond=1ms"),
        parse_fault("right:respond=3ms"),
    ]
    with EmulatedRobot(falling_step, clock, wiring=WIRING, faults=faults) as robot:
        assert (robot.left.respond_s, robot.right.respond_s) == (0.001, 0.003)
        assert robot.lines["imu"].faults == LineFaults(corrupt_p=1e-3)
        assert robot.lines["left"].faults == LineFaults(drop_p=0.5, latency_s=0.001)
        assert robot.lines["right"].faults == LineFaults(drop_p=0.5)
        clock.sleep_until(1.5)
        assert robot.right.state is DriveState.FAULT
        assert robot.left.state is not DriveState.FAULT
        clock.sleep_until(2.5)
        assert robot.left.state is DriveState.FAULT


def enable(drive, now):
    """Current mode, then the CiA-402 path to operation enabled, straight into the drive."""
    for entry, value in (
        (epos.MODES_OF_OPERATION, epos.OperationMode.CURRENT),
        (epos.CONTROLWORD, Controlword.SHUTDOWN),
        (epos.CONTROLWORD, Controlword.ENABLE_OPERATION),
    ):
        request = entry.write(value, drive.node_id)
        assert (
            drive.write_object(request.index, request.subindex, request.data, now).error_code == 0
        )


def write_setpoint(drive, current_mA, now):
    request = epos.CURRENT_SETTING.write(current_mA, drive.node_id)
    assert drive.write_object(request.index, request.subindex, request.data, now).error_code == 0


def test_a_held_robot_keeps_its_inclination_until_an_enabled_drive_takes_a_setpoint():
    """The setup's zero before enabling, and enabling itself, leave it held; the first
    setpoint to an enabled drive (the host's first cycle) lets it go."""
    clock = SimClock()
    with EmulatedRobot(falling_step, clock, wiring=WIRING, theta0_rad=0.2, hold=True) as robot:
        write_setpoint(robot.right, 0, clock.now())
        clock.sleep_until(0.5)
        enable(robot.right, clock.now())
        assert robot.right.state is DriveState.OPERATION_ENABLED
        clock.sleep_until(0.6)
        held = robot.world.snapshot()
        assert (held.theta_rad, held.theta_dot_rad_s) == (0.2, 0.0)
        write_setpoint(robot.right, 0, clock.now())
        clock.sleep_until(0.7)
        assert robot.world.snapshot().theta_rad > 0.2


def test_gateway_rejects_line_faults_for_one_drive_and_leaks_nothing():
    before = open_fds()
    with pytest.raises(ValueError, match="'drives'"):
        EmulatedRobot(
            falling_step,
            SimClock(),
            wiring=WIRING,
            gateway=True,
            faults=[parse_fault("left:drop=0.1")],
        )
    assert open_fds() == before


def test_stop_without_start_closes_the_ports(hold_ptys):
    robot = EmulatedRobot(falling_step, SimClock(), wiring=WIRING)
    paths = list(robot.ports.values())
    hold_ptys(paths)
    robot.stop()
    robot.stop()
    assert not any(os.path.exists(path) for path in paths)


# --- the command ---------------------------------------------------------------------------


@pytest.fixture
def emulate():
    """Start ``twip-hil emulate ARGS`` and read its ports line; kill it at the end if alive."""
    procs = []

    def start(*args):
        proc = subprocess.Popen(
            [sys.executable, "-m", "twip_hil", "emulate", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        procs.append(proc)
        with selectors.DefaultSelector() as sel:
            sel.register(proc.stdout, selectors.EVENT_READ)
            assert sel.select(timeout=20), "no ports line"
        return proc, json.loads(proc.stdout.readline())

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def test_emulate_serves_the_robot_until_sigint(emulate, hold_ptys):
    proc, ports = emulate("--seed", "4", "--theta0", "10")
    hold_ptys(ports.values())  # the paths can be gone at the end, not another test's pty
    assert list(ports) == ["imu", "left", "right"]
    reply = exchange(ports["imu"], 38400, GYRO_STABILIZED_VECTORS, 23)
    assert len(reply) == 23 and reply[:1] == GYRO_STABILIZED_VECTORS
    time.sleep(0.5)  # unheld, the robot would be far past 10 degrees by now
    euler = gx1.decode_reply(gx1.Command.INST_EULER, exchange(ports["imu"], 38400, b"\x0d", 11))
    assert math.degrees(euler.pitch_rad) == pytest.approx(10.0, abs=1.0)
    for role in ("left", "right"):
        assert exchange(ports[role], 115200, EPOS_READ_OBJECT, 1) == b"O"
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert out == "" and err == ""
    assert not any(os.path.exists(path) for path in ports.values())


def test_emulate_gateway_stops_on_sigterm(emulate):
    proc, ports = emulate("--gateway", "--fault", "drives:latency=1ms", "--baud-imu", "115200")
    assert list(ports) == ["imu", "drives"]
    assert exchange(ports["drives"], 115200, EPOS_READ_OBJECT, 1) == b"O"
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=10)
    assert proc.returncode == 0


def test_emulate_ends_after_its_duration(emulate):
    proc, ports = emulate("--duration", "0.3")
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert out == ""  # the ports line was the only output
    assert set(ports) == {"imu", "left", "right"}


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["--fault", "imu:drop=2"], "drop=2"),
        (["--fault", "gps:drop=0.1"], "'gps'"),
        (["--gateway", "--fault", "right:drop=0.1"], "'right'"),
        (["--theta0", "150"], "--theta0"),
        (["--theta0", "nan"], "--theta0"),
    ],
)
def test_emulate_bad_input_is_one_line_and_exit_2(args, names):
    out = subprocess.run(
        [sys.executable, "-m", "twip_hil", "emulate", *args],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert out.returncode == 2
    assert out.stdout == ""
    assert len(out.stderr.strip().splitlines()) == 1 and names in out.stderr
