"""`twip-hil run` end to end: the host code path against the emulated robot over real ptys.

Closed-loop runs use the simulated clock (deterministic, faster than real time); one short
real-time run checks the live loop with generous bounds.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocols import epos
from twip_hil.record.logread import read_log
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.summary import summarize

pytestmark = pytest.mark.timeout(120)

TWIP = [sys.executable, "-m", "twip_hil"]


def twip(*args: str, timeout: float = 90) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*TWIP, *args], capture_output=True, text=True, timeout=timeout)


def run_json(tmp_path: Path, *args: str, name: str = "run.mcap") -> tuple[dict, Path, str]:
    """The summary, the log, and "" if the run completed, else its stderr."""
    log = tmp_path / name
    out = twip("run", "--json", "--log", str(log), *args)
    assert out.stdout.strip(), out.stderr
    return json.loads(out.stdout), log, "" if out.returncode == 0 else out.stderr


def control_values(log: Path) -> list[tuple[float, float, float, float, float]]:
    recorded = read_log(log, topics=frozenset({"/control"}))
    return [
        (
            m["theta_rad"],
            m["theta_dot_rad_s"],
            m["phi_dot_rad_s"],
            m["tau_asked_Nm"],
            m["tau_sent_Nm"],
        )
        for _, m in recorded.messages("/control")
    ]


def requests_written(log: Path, role: str) -> list[epos.WriteObject]:
    """Every WriteObject the host sent on a drive line, found in the raw serial tap by its
    valid CRC: a try broken off and sent again (its opcode twice) is found as well."""
    recorded = read_log(log, topics=frozenset({f"/serial/{role}/tx"}))
    sent = b"".join(base64.b64decode(m["data"]) for _, m in recorded.messages(f"/serial/{role}/tx"))
    size = epos.frame_length(3)
    written = []
    for i in range(len(sent) - size + 1):
        raw = sent[i : i + size]
        if raw[0] == epos.Opcode.WRITE_OBJECT and raw[1] == 3 and epos.crc_residue(raw) == 0:
            frame = epos.Frame(raw[0], raw[2:-2], int.from_bytes(raw[-2:], "little"), True)
            written.append(epos.decode_request(frame))
    return written


def assert_disabled(log: Path, role: str) -> None:
    """The last setpoint written is 0 mA, and the last controlword is shutdown."""
    written = requests_written(log, role)
    currents = [w for w in written if w.index == 0x2030]
    controlwords = [w for w in written if w.index == 0x6040]
    assert int.from_bytes(currents[-1].data[:2], "little", signed=True) == 0
    assert int.from_bytes(controlwords[-1].data[:2], "little") == epos.Controlword.SHUTDOWN


def test_sim_clock_run_balances_from_20_degrees(tmp_path: Path):
    summary, log, status = run_json(tmp_path, "--clock", "sim", "--theta0", "20", "--duration", "6")
    assert status == "", status
    assert summary["faults"] == []
    assert summary["cycles"] == 600
    assert summary["settling_time_s"] is not None and summary["settling_time_s"] < 3.0
    assert abs(summary["phi_dot_final_rad_s"]) < 0.05
    assert abs(summary["theta_deg"]["final"]) < 0.5
    for topic in (
        "/imu",
        "/control",
        "/loop",
        "/plant/truth",
        "/events",
        "/drive/left/state",
        "/drive/right/state",
        "/drive/left/command",
        "/drive/right/command",
        "/serial/imu/rx",
        "/serial/imu/tx",
        "/serial/left/rx",
        "/serial/left/tx",
        "/serial/right/rx",
        "/serial/right/tx",
    ):
        assert summary["channels"].get(topic, 0) > 0, topic
    assert summary == summarize(log)


@pytest.mark.parametrize("faults", [(), ("--fault", "left:drop=0.002")])
def test_sim_clock_runs_are_deterministic(tmp_path: Path, faults: tuple[str, ...]):
    """With a lossy line too: each transaction it breaks ends once the simulated world is
    quiet (nothing in flight), and the runs stay the same."""
    args = ("--clock", "sim", "--theta0", "30", "--duration", "2", *faults)
    summary, first, _ = run_json(tmp_path, *args, name="a.mcap")
    again, second, _ = run_json(tmp_path, *args, name="b.mcap")
    assert summary["serial_errors"] == again["serial_errors"]
    assert (summary["serial_errors"].get("left", 0) > 0) == bool(faults)  # the fault bit
    a, b = control_values(first), control_values(second)
    assert len(a) == 200
    assert a == b


def sim_run_in_process(tmp_path: Path, name: str) -> Path:
    """A short closed-loop run on the simulated clock, in this process; its log."""
    from twip_hil.clock import SimClock
    from twip_hil.host import config as configuration
    from twip_hil.host import emulated
    from twip_hil.host.run import execute

    clock = SimClock()
    cfg = configuration.load(None, {"loop": {"duration_s": 0.3}, "imu": {"mode": "poll"}})
    options = emulated.EmulatedOptions(theta0_deg=10.0)
    robot = emulated.build(options, cfg.params, clock, baud_imu=38400, baud_drives=115200)
    with robot:
        result = execute(cfg, clock, robot.ports, tmp_path / name, RunMetadata(rate_hz=100.0))
    assert result.reason is None, result.reason
    return result.log_path


def test_a_host_held_up_mid_handshake_on_the_sim_clock_runs_the_same(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """A loaded machine holds the host up while a drive's ready-ack or response waits to be
    read, for longer than the drive's frame timeout (50 ms) of real time: on the simulated
    clock nothing has moved, the drive keeps the frame, and every byte on the drive lines is
    the same as in a run that nothing held up."""
    from twip_hil.host.drivers import line

    calm = sim_run_in_process(tmp_path, "calm.mcap")
    read = line.read_available
    reads = iter(range(1_000_000))

    def held_up(port, role: str) -> bytes:
        if role != "imu" and next(reads) % 25 == 5:
            time.sleep(0.08)
        return read(port, role)

    monkeypatch.setattr(line, "read_available", held_up)
    slow = sim_run_in_process(tmp_path, "slow.mcap")
    assert next(reads) > 100  # a few holds
    for topic in ("/serial/left/tx", "/serial/left/rx", "/serial/right/tx", "/serial/right/rx"):
        a, b = (read_log(log, topics=frozenset({topic})).messages(topic) for log in (calm, slow))
        sent = [b"".join(base64.b64decode(m["data"]) for _, m in run) for run in (a, b)]
        assert sent[0] == sent[1], topic
    assert control_values(calm) == control_values(slow)
    assert not any(summarize(slow)["serial_errors"].values())


def test_fig3_start_settles_within_5_s_under_the_motor_limit(tmp_path: Path):
    summary, _, status = run_json(tmp_path, "--clock", "sim", "--theta0", "76", "--duration", "8")
    assert status == "", status
    assert summary["settling_time_s"] is not None and summary["settling_time_s"] < 5.0
    assert summary["tau_Nm"]["max_abs"] <= 8.0 + 1e-9


def test_gateway_mode_balances(tmp_path: Path):
    summary, _, status = run_json(
        tmp_path, "--clock", "sim", "--gateway", "--theta0", "20", "--duration", "5"
    )
    assert status == "", status
    assert summary["settling_time_s"] is not None and summary["settling_time_s"] < 3.0
    assert summary["channels"].get("/serial/drives/tx", 0) > 0


def test_dry_run_never_writes_a_setpoint(tmp_path: Path):
    summary, log, status = run_json(
        tmp_path, "--clock", "sim", "--dry-run", "--theta0", "5", "--duration", "0.5"
    )
    assert status == "", status
    assert "/drive/left/command" not in summary["channels"]
    for role in ("left", "right"):  # only the line's frame timeout (0x2005), set and restored
        assert {w.index for w in requests_written(log, role)} == {0x2005}


@pytest.mark.parametrize(
    ("fault", "needle"),
    [
        ("left:fault=overcurrent@1s", "left: drive fault 0x2310"),
        ("imu:silent@1s", "imu: no new sample"),
        ("right:disconnect=1s", "right: line failure"),
    ],
)
def test_faults_end_the_run_with_the_drives_disabled(tmp_path: Path, fault: str, needle: str):
    log = tmp_path / "fault.mcap"
    out = twip(
        "run",
        "--clock",
        "sim",
        "--log",
        str(log),
        "--theta0",
        "5",
        "--duration",
        "4",
        "--fault",
        fault,
    )
    assert out.returncode == 1
    last = out.stderr.strip().splitlines()[-1]
    assert needle in last, out.stderr
    summary = summarize(log)
    assert summary["faults"] and needle in summary["faults"][-1]["message"]
    assert 0.9 <= summary["duration_s"] < 1.5  # the fault came at 1 s of emulated time
    for role in ("left", "right"):
        if role not in fault:
            assert_disabled(log, role)


def test_a_tilt_beyond_the_limit_is_a_fault(tmp_path: Path):
    # Armed at 20 degrees, motors too weak to hold it: past the 30 degree limit it cannot be
    # back inside within 0.2 s.
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        "[loop]\ntilt_limit_deg = 30\ntilt_grace_s = 0.2\narm_below_deg = 25\n"
        "[params]\nmotor_torque_limit_Nm = 0.05\n"
    )
    log = tmp_path / "tilt.mcap"
    out = twip(
        "run",
        "--clock",
        "sim",
        "--config",
        str(cfg),
        "--theta0",
        "20",
        "--log",
        str(log),
        "--duration",
        "3",
    )
    assert out.returncode == 1
    assert "beyond the 30 deg limit" in out.stderr.strip().splitlines()[-1]
    assert_disabled(log, "left")


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--port", "imu"), "bad --port"),
        (("--port", "gps=/dev/null"), "bad --port"),
        (("--port", "imu=/dev/ttyS99"), "ports missing for left, right"),
        (("--clock", "wall"), "bad --clock"),
        (("--rate", "0"), "command line: [loop] rate_hz must be within 1..1000 Hz"),
        (("--fault", "imu:explode=1"), "explode"),
        (
            (
                "--port",
                "imu=/dev/a",
                "--port",
                "left=/dev/b",
                "--port",
                "right=/dev/c",
                "--clock",
                "sim",
            ),
            "only for the emulated robot",
        ),
    ],
)
def test_bad_usage_is_one_line_and_exit_2(tmp_path: Path, args: tuple[str, ...], needle: str):
    out = twip("run", "--log", str(tmp_path / "x.mcap"), *args)
    assert out.returncode == 2, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert needle in out.stderr
    assert "Traceback" not in out.stderr


def test_print_config_shows_the_effective_values():
    out = twip("run", "--print-config", "--rate", "50")
    assert out.returncode == 0
    assert "rate_hz = 50.0" in out.stdout
    assert "[weights]" in out.stdout


@pytest.fixture
def emulator(hold_ptys):
    """``twip-hil emulate``'s ports, held open by the test: its ptys' numbers stay its own."""
    proc = subprocess.Popen(
        [*TWIP, "emulate", "--theta0", "15"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
        ports = json.loads(line)
        hold_ptys(ports.values())
        yield ports
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_real_time_run_against_emulate_in_another_process(tmp_path: Path, emulator: dict):
    # Shared CI machines stall processes for 100-300 ms now and then; the emulator is one.
    # Generous line timeouts keep such a stall from ending the run on a "dead" drive.
    cfg = tmp_path / "patient.toml"
    cfg.write_text("[drives]\ncycle_timeout_s = 0.4\nframe_timeout_ms = 200\nretries = 3\n")
    ports = [f"--port={role}={path}" for role, path in emulator.items()]
    summary, log, status = run_json(tmp_path, *ports, "--config", str(cfg), "--duration", "5")
    assert status == "", status
    # The rate this machine allows, and the balance that needs it, are the loop benchmark's
    # to measure (a loaded two-core machine has run this loop at 10 Hz) and the sim-clock
    # tests' to check. Asserted: the real-time path ran its loop through the duration, a
    # cycle a /control message, and left both drives disabled.
    assert summary["cycles"] > 0 and summary["channels"]["/control"] == summary["cycles"]
    assert summary["faults"] == [], summary
    assert {e["state"] for e in summary["drives_end"].values()} == {"disabled"}, summary
    for role in ("left", "right"):
        assert_disabled(log, role)


def test_real_time_emulated_robot_in_its_own_process_keeps_faults_and_truth(tmp_path: Path):
    log = tmp_path / "child.mcap"
    out = twip(
        "run", "--theta0", "5", "--duration", "4", "--log", str(log),
        "--fault", "left:fault=overcurrent@1.5s",
    )  # fmt: skip
    assert out.returncode == 1, out.stderr
    assert "left: drive fault 0x2310" in out.stderr.strip().splitlines()[-1]
    summary = summarize(log)
    assert summary["channels"]["/plant/truth"] == summary["cycles"] > 0
    assert summary["target_rate_hz"] == 100.0 and summary["rate_hz"] > 0
    assert_disabled(log, "right")


def test_wrong_baud_is_reported(tmp_path: Path, emulator: dict):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[imu]\nbaud = 115200\n")
    ports = [f"--port={role}={path}" for role, path in emulator.items()]
    out = twip(
        "run", "--config", str(cfg), *ports, "--log", str(tmp_path / "b.mcap"), "--duration", "1"
    )
    assert out.returncode == 1
    assert "imu: no answer" in out.stderr


def test_sigint_in_the_background_stops_cleanly(tmp_path: Path, wait_for_the_loop):
    log = tmp_path / "int.mcap"
    # A shell starting a background job sets SIGINT to ignored; run must still handle it.
    proc = subprocess.Popen(
        ["sh", "-c", f"trap '' INT; {' '.join(TWIP)} run --theta0 5 --log {log} & wait $!"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    wait_for_the_loop(log, proc)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=20)
    # No --duration: it runs "until Ctrl-C", so Ctrl-C is its normal end.
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert log.exists()
    summary = summarize(log)
    assert summary["cycles"] > 0  # it was running (the rate is the benchmark's to measure)
    assert summary["faults"] == []
    assert {e["state"] for e in summary["drives_end"].values()} == {"disabled"}
    events = [m["message"] for _, m in read_log(log).messages("/events")]
    assert any(m.startswith("state: run stopped by SIGINT") for m in events), events


def test_a_drive_without_the_optional_objects_still_runs(tmp_path: Path):
    """Another EPOS emulator (or firmware) may lack 0x2005 and 0x6061: the run goes on."""
    import functools

    from fakes.robot import EmulatedRobot
    from twip_hil.clock import SimClock
    from twip_hil.control.model import rk4_step
    from twip_hil.host import config as configuration
    from twip_hil.host import emulated
    from twip_hil.host.run import execute

    clock = SimClock()
    cfg = configuration.load(None, {"loop": {"duration_s": 1.0}, "imu": {"mode": "poll"}})
    step = functools.partial(rk4_step, cfg.params)
    robot = EmulatedRobot(step, clock, wiring=emulated.wiring(cfg.drives), hold=True)
    missing = {(0x2005, 0), (0x6061, 0)}
    for drive in (robot.left, robot.right):
        read, write = drive.read_object, drive.write_object

        def strict_read(index, sub, now, read=read):
            if (index, sub) in missing:
                return epos.ReadObjectResponse(epos.AbortCode.OBJECT_DOES_NOT_EXIST)
            return read(index, sub, now)

        def strict_write(index, sub, data, now, write=write):
            if (index, sub) in missing:
                return epos.WriteObjectResponse(epos.AbortCode.OBJECT_DOES_NOT_EXIST)
            return write(index, sub, data, now)

        drive.read_object, drive.write_object = strict_read, strict_write
    warned = []
    with robot:
        result = execute(
            cfg, clock, robot.ports, tmp_path / "strict.mcap", RunMetadata(), warn=warned.append
        )
    assert result.reason is None
    assert summarize(result.log_path)["cycles"] == 100
    assert any("0x2005" in w for w in warned) and any("cannot check the mode" in w for w in warned)


def test_the_calculation_cycle_is_written_once_and_announced(tmp_path: Path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[imu]\ncalc_cycle = "10ms"\n')
    log = tmp_path / "cc.mcap"
    out = twip(
        "run", "--clock", "sim", "--config", str(cfg), "--duration", "0.2", "--log", str(log)
    )
    assert out.returncode == 0, out.stderr
    assert "calculation cycle set to 10 ms in EEPROM" in out.stderr
    recorded = read_log(log, topics=frozenset({"/serial/imu/tx"}))
    sent = b"".join(base64.b64decode(m["data"]) for _, m in recorded.messages("/serial/imu/tx"))
    # 0x29 writes (JAV's 100 Hz set): 238 <- 4, 240 <- 10, 242 <- 250, 246 <- 10
    for frame in (
        "29 71 00 EE 00 04 AA",
        "29 71 00 F0 00 0A AA",
        "29 71 00 F2 00 FA AA",
        "29 71 00 F6 00 0A AA",
    ):
        assert bytes.fromhex(frame) in sent


@pytest.mark.parametrize("fault", ["drives:corrupt=5e-4", "drives:drop=5e-4", "imu:corrupt=2e-3"])
def test_a_noisy_line_is_ridden_out_by_retries(tmp_path: Path, fault: str):
    summary, _, status = run_json(
        tmp_path, "--clock", "sim", "--theta0", "10", "--duration", "3", "--fault", fault
    )
    assert status == "", status
    assert summary["cycles"] == 300
    assert sum(summary["serial_errors"].values()) > 0  # there were errors, and they were absorbed
    assert summary["settling_time_s"] is not None
