"""The safe stop, checked on the device side: whatever ends a run, every emulated drive that can
still be reached ends with its current setpoint (0x2030) at 0 and its power stage off, and the
run reports each one it cannot reach.

A fault campaign (every fault kind of the --fault grammar, on every role, at a time or two) runs
in-process on the simulated clock and asks the emulated drives themselves afterwards; a few
cases run in real time; a few against ``twip-hil emulate`` in another process, whose drives are
asked with a fresh client after the run, also across a SIGSTOP/SIGCONT freeze of the devices.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import hold_pty
from doubles import ScriptedPort

from protocols import epos
from twip_hil.clock import RealClock, SimClock
from twip_hil.host import config as configuration
from twip_hil.host import emulated
from twip_hil.host.drivers import EposDrive, EposLine, Exchange, open_port
from twip_hil.host.run import execute
from twip_hil.host.shutdown import DISABLED_STATES, stop_drives
from twip_hil.record.logread import read_log
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.summary import summarize

pytestmark = pytest.mark.timeout(60)

TWIP = [sys.executable, "-m", "twip_hil"]
SETUP_S = 0.0  # on the simulated clock the set-up takes no time: faults at 0 hit it
LOOP_S = 0.3  # ... and faults at this time hit the loop
# Quick to give up on a silent line, so that the campaign stays short: each shutdown request
# gets its shortest budget where the line dies, and the default (1 s) on a noisy line.
QUICK = {"imu": {"timeout_s": 0.1}, "drives": {"timeout_s": 0.05, "retries": 1}}
SHORTEST_BUDGET = {"shutdown_timeout_s": 0.1}


def setpoint_mA(drive, now: float) -> int:
    """The emulated drive's own current setpoint, read from its object dictionary."""
    response = drive.read_object(epos.CURRENT_SETTING.index, 0, now)
    return epos.CURRENT_SETTING.decode(response.data)


def line_dies(spec: str) -> bool:
    """Whether the fault leaves the line dead at the run's end on the simulated clock (a
    stall too: simulated time stands still while the host waits for the line)."""
    return any(f"{kind}=" in spec for kind in ("disconnect", "hangup", "stall"))


def drive_roles(spec: str) -> set[str]:
    """The drives whose line the spec kills (none for the IMU or a drive fault)."""
    role = spec.partition(":")[0]
    if not line_dies(spec) or role == "imu":
        return set()
    return {"left", "right"} if role == "drives" else {role}


def run_in_process(
    tmp_path: Path,
    faults: tuple[str, ...],
    *,
    gateway: bool = False,
    clock_kind: str = "sim",
    duration_s: float = 1.0,
    overrides: dict | None = None,
):
    clock = SimClock() if clock_kind == "sim" else RealClock()
    settings = {"loop": {"duration_s": duration_s}, "imu": {}, "drives": {}}
    if clock_kind == "sim":
        settings["imu"]["mode"] = "poll"
    for section, values in (overrides or {}).items():
        settings[section] = settings.get(section, {}) | values
    cfg = configuration.load(None, settings)
    options = emulated.EmulatedOptions(theta0_deg=5.0, gateway=gateway, faults=faults)
    robot = emulated.build(options, cfg.params, clock, baud_imu=38400, baud_drives=115200)
    if clock_kind == "real":
        emulated.serve_promptly()
    with robot:
        result = execute(cfg, clock, robot.ports, tmp_path / "run.mcap", RunMetadata(rate_hz=100.0))
    return result, robot, clock


def was_enabled(log: Path, role: str) -> bool:
    """Whether the run's setup enabled the drive (its /events say so)."""
    events = read_log(log, topics=frozenset({"/events"})).messages("/events")
    return any(
        m["message"].startswith(f"state: {role}: EPOS")
        and m["message"].endswith("current mode enabled")
        for _, m in events
    )


def assert_safe_end(result, robot, clock, dead: set[str]) -> dict:
    """Device side: every drive on a live line disabled at 0 mA; the report agrees (a drive
    reported disabled is off at 0 mA, one left on is reported unreachable)."""
    summary = summarize(result.log_path)
    ends = summary.get("drives_end", {})
    for role, drive in (("left", robot.left), ("right", robot.right)):
        held = setpoint_mA(drive, clock.now())
        off = drive.state in DISABLED_STATES
        if role not in dead:
            assert off and held == 0, (role, drive.state, held, summary["faults"])
        if role in ends:
            end = ends[role]
            if end["state"] == "disabled":
                assert off and held == 0 and end["setpoint_mA"] == 0, (role, end, held)
            else:
                assert role in dead, (role, end)
                # One this run enabled may be on: the reason says so; one never enabled
                # holds no current and is left out of it.
                named = f"{role} drive unreachable" in result.reason
                if was_enabled(result.log_path, role) or not off or held != 0:
                    assert named and "cut its power" in result.reason, (role, result.reason)
            if not off:
                assert end["state"] == "unreachable", (role, end)
    if ends:  # the robot was opened: both drives are reported, the last command is the zero
        assert set(ends) == {"left", "right"}
        log = read_log(result.log_path)
        for role in ("left", "right"):
            commands = log.messages(f"/drive/{role}/command")
            if commands:
                assert commands[-1][1] == {"current_mA": 0, "controlword": 6}
    return summary


def campaign() -> list[tuple[str, bool]]:
    """(fault spec, gateway): every fault kind of the grammar on every role, at set-up or in
    the loop (probabilistic faults act all along)."""
    timed = ("stall={t}+0.2", "disconnect={t}", "hangup={t}")
    cases = []
    for role, gateway in (("imu", False), ("left", False), ("right", False), ("drives", False),
                          ("drives", True)):  # fmt: skip
        event = "silent@{t}" if role == "imu" else "fault=overcurrent@{t}"
        cases += [(f"{role}:corrupt=0.02", gateway), (f"{role}:drop=0.02", gateway)]
        for kind in (*timed, event):
            for t in (LOOP_S,) if gateway else (SETUP_S, LOOP_S):
                cases.append((f"{role}:{kind.format(t=t)}", gateway))
    return cases


@pytest.mark.parametrize(("spec", "gateway"), campaign())
def test_fault_campaign_leaves_every_reachable_drive_at_zero_and_disabled(
    tmp_path: Path, spec: str, gateway: bool
):
    overrides = QUICK
    if line_dies(spec):
        overrides = QUICK | {"drives": QUICK["drives"] | SHORTEST_BUDGET}
    result, robot, clock = run_in_process(
        tmp_path, (spec,), gateway=gateway, duration_s=0.6, overrides=overrides
    )
    dead = drive_roles(spec)
    summary = assert_safe_end(result, robot, clock, dead)
    if dead and "drives_end" in summary:
        assert result.reason is not None
        assert {r for r, e in summary["drives_end"].items() if e["state"] == "unreachable"} == dead


def test_a_lost_line_leaves_the_other_drive_disabled_at_zero(tmp_path: Path):
    """The issue's case: the left adapter pulled at 0.5 s (default budgets)."""
    result, robot, clock = run_in_process(tmp_path, ("left:hangup=0.5",), duration_s=2.0)
    summary = assert_safe_end(result, robot, clock, {"left"})
    assert summary["drives_end"]["right"]["state"] == "disabled"
    left = summary["drives_end"]["left"]
    sent = [m["current_mA"] for _, m in read_log(result.log_path).messages("/drive/left/command")]
    loop_sent = sent[:-1]  # the shutdown's zero comes last
    # It reports the last setpoint the drive acknowledged, which is what the drive holds.
    held = setpoint_mA(robot.left, clock.now())
    assert left["state"] == "unreachable" and left["setpoint_mA"] == held
    assert held in loop_sent and held != 0
    assert f"left drive unreachable, last acknowledged setpoint {held} mA" in result.reason
    assert "cut its power" in result.reason


@pytest.mark.parametrize("at_s", [0.5, 0.73, 1.01])
def test_a_cut_line_reports_the_setpoint_the_drive_holds(tmp_path: Path, at_s: float):
    """The reason names the setpoint the drive acknowledged, not the one asked after it: the
    emulated drive, asked afterwards, holds exactly that value."""
    result, robot, clock = run_in_process(tmp_path, (f"left:hangup={at_s}",), duration_s=2.0)
    assert_safe_end(result, robot, clock, {"left"})
    held = setpoint_mA(robot.left, clock.now())
    asked = [m["current_mA"] for _, m in read_log(result.log_path).messages("/drive/left/command")]
    assert held != 0 and held in asked
    (value,) = re.findall(
        r"left drive unreachable, last acknowledged setpoint (-?\d+) mA", result.reason
    )
    assert int(value) == held, (result.reason, held)
    last_asked = asked[-2]  # the shutdown's zero comes last
    if last_asked != held:  # the line died under that write (0.73 s and 1.01 s here)
        assert f"({last_asked} mA asked after it, unconfirmed)" in result.reason


def test_a_drive_never_enabled_is_not_said_to_need_its_power_cut(tmp_path: Path):
    """A line dead from the start: the drive was never enabled, so the reason is the line's
    failure alone, with no power to cut; the summary still says the drive was not reached."""
    result, robot, clock = run_in_process(tmp_path, ("left:disconnect=0",), overrides=QUICK)
    summary = assert_safe_end(result, robot, clock, {"left"})
    assert robot.left.state is not epos.DriveState.OPERATION_ENABLED
    assert setpoint_mA(robot.left, clock.now()) == 0
    assert result.reason.startswith("left: ") and ";" not in result.reason, result.reason
    assert "unreachable" not in result.reason and "cut its power" not in result.reason
    assert summary["drives_end"]["left"]["state"] == "unreachable"


@pytest.mark.parametrize(
    "spec",
    [
        "left:hangup=1",
        "right:disconnect=1",
        "drives:latency=3ms",
        "left:stall=1+0.3",
    ],
)
def test_real_time_faults_leave_every_reachable_drive_at_zero_and_disabled(
    tmp_path: Path, spec: str
):
    # Real time: a stall ends while the shutdown still tries, so that drive must be reached.
    # The default shutdown budget: the live drive's, which a loaded machine's stalls outlast
    # at the shortest (a disconnected drive waits it out, a second at most).
    dead = {spec.partition(":")[0]} if "hangup" in spec or "disconnect" in spec else set()
    result, robot, clock = run_in_process(tmp_path, (spec,), clock_kind="real", duration_s=1.6)
    summary = assert_safe_end(result, robot, clock, dead)
    assert {r for r, e in summary["drives_end"].items() if e["state"] == "unreachable"} == dead


def default_robot(clock: SimClock):
    """The emulated robot as ``run`` builds it by default, at its default bauds."""
    return emulated.build(
        emulated.EmulatedOptions(), configuration.RunConfig().params, clock,
        baud_imu=38400, baud_drives=115200,
    )  # fmt: skip


def test_a_port_that_raises_anything_does_not_stop_the_other_drive():
    clock = SimClock()
    robot = default_robot(clock)
    with robot:
        good = open_port(robot.ports["right"], 115200, "right")
        bad_fd = os.open(os.devnull, os.O_RDONLY)
        try:
            broken = ScriptedPort(fd=bad_fd, broken=True)  # fails as no serial library says
            lines = [EposLine(broken, "left"), EposLine(good, "right")]
            left, right = (EposDrive(line, line.role, node_id=0) for line in lines)
            exchange = Exchange(clock, lines)
            right.setup(exchange, enable=True)
            exchange.call(lines[1], epos.CURRENT_SETTING.write(300, 0), 0.5)
            assert robot.right.state is epos.DriveState.OPERATION_ENABLED
            ends = stop_drives(exchange, (left, right), budget_s=0.5, step_timeout_s=0.1)
        finally:
            good.close()
            os.close(bad_fd)
    assert [e.state for e in ends] == ["unreachable", "disabled"]
    assert "adapter driver bug" in ends[0].problem
    assert robot.right.state is epos.DriveState.READY_TO_SWITCH_ON
    assert setpoint_mA(robot.right, clock.now()) == 0


def test_a_dry_run_stops_only_a_drive_it_finds_enabled():
    clock = SimClock()
    robot = default_robot(clock)
    with robot:
        ports = [open_port(robot.ports[role], 115200, role) for role in ("left", "right")]
        try:
            lines = [
                EposLine(port, role) for port, role in zip(ports, ("left", "right"), strict=True)
            ]
            left, right = (EposDrive(line, line.role, node_id=0) for line in lines)
            exchange = Exchange(clock, lines)
            left.setup(exchange, enable=True)  # left on (someone else's run), right off
            exchange.call(lines[0], epos.CURRENT_SETTING.write(-200, 0), 0.5)
            right.setup(exchange, enable=False)
            ends = stop_drives(exchange, (left, right), budget_s=0.5, step_timeout_s=0.1,
                               write=False)  # fmt: skip
        finally:
            for port in ports:
                port.close()
    assert [e.state for e in ends] == ["disabled", "disabled"]
    assert robot.left.state is epos.DriveState.READY_TO_SWITCH_ON
    assert setpoint_mA(robot.left, clock.now()) == 0
    assert robot.right.state is epos.DriveState.SWITCH_ON_DISABLED  # no shutdown written to it


# --- against `twip-hil emulate` in another process -------------------------------------------


_HELD: dict[int, list[int]] = {}  # an emulator's pid -> its ports, held open until it stops


def start_emulator(*args: str) -> tuple[subprocess.Popen[str], dict[str, str]]:
    """``twip-hil emulate ARGS`` and its ports, each held open (``hold_pty``) until
    ``stop_emulator``: a line that hangs up frees its pty, and the run or a fresh client
    opening that path later must not meet another test's pty of the same number."""
    proc = subprocess.Popen(
        [*TWIP, "emulate", "--theta0", "5", *args], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None
    ports = json.loads(proc.stdout.readline())
    _HELD[proc.pid] = [hold_pty(path) for path in ports.values()]
    return proc, ports


def stop_emulator(proc: subprocess.Popen[str]) -> None:
    proc.send_signal(signal.SIGCONT)
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
    for fd in _HELD.pop(proc.pid, []):
        os.close(fd)


def ask_drive(path: str) -> tuple[int, int] | None:
    """(statusword, current setpoint) from an emulated drive, with a fresh client; None if
    its port is gone."""
    if not os.path.exists(path):
        return None
    port = open_port(path, 115200, "probe")
    try:
        line = EposLine(port, "probe")
        exchange = Exchange(RealClock(), [line])
        values = [
            entry.decode(exchange.call(line, entry.read(0), 0.5).data)
            for entry in (epos.STATUSWORD, epos.CURRENT_SETTING)
        ]
    finally:
        port.close()
    return values[0], values[1]


def run_against(ports: dict[str, str], log: Path, *, freeze=None, duration_s: float = 4.0):
    """`twip-hil run --port ...` for ``duration_s``; ``freeze`` = (process, after_s, for_s,
    wait_for_the_loop) stops that process for a while, ``after_s`` after the run's loop has
    started. Returns (exit status, summary, stderr)."""
    args = [f"--port={role}={path}" for role, path in ports.items()]
    run = subprocess.Popen(
        [*TWIP, "run", *args, "--duration", str(duration_s), "--json", "--log", str(log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    if freeze is not None:
        target, after_s, for_s, wait_for_the_loop = freeze
        wait_for_the_loop(log, run)
        time.sleep(after_s)
        target.send_signal(signal.SIGSTOP)
        time.sleep(for_s)
        target.send_signal(signal.SIGCONT)
    out, err = run.communicate(timeout=40)
    return run.returncode, json.loads(out), err


def assert_device_side_disabled(ports: dict[str, str], roles: tuple[str, ...]) -> None:
    for role in roles:
        answer = ask_drive(ports[role])
        assert answer is not None, role
        statusword, held = answer
        assert epos.decode_statusword(statusword) in DISABLED_STATES, (role, hex(statusword))
        assert held == 0, (role, held)


# The emulator's fault times count from its start, and the run's own start (an interpreter
# and its imports) takes seconds on a loaded machine: the hang-up comes well after that, and
# the run lasts past it.
HANGUP_S = 6.0


@pytest.mark.parametrize("spec", [f"left:hangup={HANGUP_S:g}", "right:corrupt=0.02"])
def test_emulate_in_another_process_is_left_disabled(tmp_path: Path, spec: str):
    proc, ports = start_emulator("--fault", spec)
    try:
        duration_s = HANGUP_S + 2.0 if "hangup" in spec else 4.0
        status, summary, err = run_against(ports, tmp_path / "run.mcap", duration_s=duration_s)
        alive = ("right",) if "hangup" in spec else ("left", "right")
        assert_device_side_disabled(ports, alive)
        assert "Traceback" not in err
        if "hangup" in spec:
            # Its loop ran before the hang-up (else the run could not open the left line)
            assert summary["cycles"] > 0, err
            assert status == 1 and "left drive unreachable" in err
            assert summary["drives_end"]["left"]["state"] == "unreachable"
        assert all(summary["drives_end"][role]["state"] == "disabled" for role in alive)
    finally:
        stop_emulator(proc)


def test_a_freeze_of_the_devices_still_ends_with_both_drives_disabled(
    tmp_path: Path, wait_for_the_loop
):
    """SIGSTOP the emulator mid-run for 0.5 s, then (another emulator: the first robot has
    fallen, and would not arm) for 2 s: the run ends on the silence, and its shutdown waits
    long enough to reach both drives once they thaw."""
    for n, freeze_s in enumerate((0.5, 2.0)):
        proc, ports = start_emulator()
        try:
            status, summary, err = run_against(
                ports,
                tmp_path / f"freeze-{n}.mcap",
                freeze=(proc, 1.0, freeze_s, wait_for_the_loop),
                duration_s=6,
            )
            assert status == 1, err  # the silence is a fault
            assert "Traceback" not in err
            assert_device_side_disabled(ports, ("left", "right"))
            assert {e["state"] for e in summary["drives_end"].values()} == {"disabled"}, summary
        finally:
            stop_emulator(proc)


# --- signals -----------------------------------------------------------------------------------


def start_run(tmp_path: Path, *args: str) -> tuple[subprocess.Popen[str], Path]:
    log = tmp_path / "sig.mcap"
    proc = subprocess.Popen(
        [*TWIP, "run", "--json", "--log", str(log), "--theta0", "5", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return proc, log


def wait_for_log(log: Path, seconds: float = 20) -> None:
    deadline = time.monotonic() + seconds
    while not Path(f"{log}.active").exists() and not log.exists():
        assert time.monotonic() < deadline
        time.sleep(0.02)


def caught_sighup(pid: int) -> bool:
    """Whether the process has installed a SIGHUP handler: the entry point's first act."""
    with open(f"/proc/{pid}/status") as f:
        mask = next(line for line in f if line.startswith("SigCgt:")).split()[1]
    return bool(int(mask, 16) & (1 << (signal.SIGHUP - 1)))


def finish(proc: subprocess.Popen[str], log: Path) -> tuple[dict, str]:
    out, err = proc.communicate(timeout=30)
    assert "Traceback" not in err, err
    assert out.strip(), err
    assert log.exists() and not Path(f"{log}.active").exists()
    return json.loads(out), err


def test_more_ctrl_c_do_not_cut_the_shutdown_short(tmp_path: Path):
    proc, log = start_run(tmp_path)
    wait_for_log(log)
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    for gap_s in (0.025, 0.05, 0.075):  # into the shutdown, the log's close, the summary
        time.sleep(gap_s)
        proc.send_signal(signal.SIGINT)
    summary, err = finish(proc, log)
    assert proc.returncode == 0, err  # no --duration: Ctrl-C is the run's normal end
    assert summary["faults"] == []
    assert {e["state"] for e in summary["drives_end"].values()} == {"disabled"}


def test_ctrl_c_at_the_first_moment_ends_the_run_safely(tmp_path: Path):
    proc, log = start_run(tmp_path)
    deadline = time.monotonic() + 10
    while not caught_sighup(proc.pid):
        assert time.monotonic() < deadline
        time.sleep(0.001)
    proc.send_signal(signal.SIGINT)  # before the command line is even parsed
    summary, err = finish(proc, log)
    assert proc.returncode == 0, err
    assert summary["cycles"] == 0
    assert {e["state"] for e in summary["drives_end"].values()} == {"disabled"}


def test_a_signal_ends_a_slow_loop_at_once_and_sigterm_is_a_fault(tmp_path: Path):
    proc, log = start_run(tmp_path, "--rate", "1")  # the slowest rate allowed: a 1 s period
    wait_for_log(log)
    time.sleep(1.5)
    proc.send_signal(signal.SIGTERM)
    sent = time.monotonic()
    summary, err = finish(proc, log)
    assert time.monotonic() - sent < 5.0
    assert proc.returncode == 1
    assert err.strip().splitlines()[-1] == "twip-hil run: interrupted by SIGTERM"
    assert {e["state"] for e in summary["drives_end"].values()} == {"disabled"}
