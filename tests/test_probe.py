"""``twip-hil ports`` and ``twip-hil probe`` against ``twip-hil emulate`` over real ptys."""

import json
import os
import subprocess
import sys

import pytest

from fakes.epos import EposDrive as EmulatedDrive
from fakes.robot import EmulatedRobot
from protocols.epos import DriveState
from twip_hil import budget
from twip_hil.clock import RealClock
from twip_hil.control.model import TwipParams
from twip_hil.host import config as configuration
from twip_hil.host import probe as probing
from twip_hil.host.emulated import EmulatedOptions, build

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def emulate(hold_ptys):
    """Start ``twip-hil emulate ARGS``; returns its ports, held open by the test (their
    numbers stay its own); stopped at the end."""
    procs = []

    def start(*args):
        proc = subprocess.Popen(
            [sys.executable, "-m", "twip_hil", "emulate", "--duration", "40", *args],
            stdout=subprocess.PIPE,
            text=True,
        )
        procs.append(proc)
        ports = json.loads(proc.stdout.readline())
        hold_ptys(ports.values())
        return ports

    yield start
    for proc in procs:
        proc.terminate()
        proc.wait(timeout=10)


def twip_hil(*args):
    return subprocess.run(
        [sys.executable, "-m", "twip_hil", *args], capture_output=True, text=True, timeout=50
    )


def test_probe_tells_the_imu_from_the_drives_and_an_empty_line(emulate, tmp_path):
    ports = emulate()
    master, slave = os.openpty()  # a line with nothing on the other end
    try:
        bare = os.ttyname(slave)
        out = twip_hil(
            "probe", ports["imu"], ports["left"], ports["right"], bare, "--json",
            "--write-config", str(tmp_path / "robot.toml"),
        )  # fmt: skip
    finally:
        os.close(master)
        os.close(slave)
    assert out.returncode == 0, out.stderr
    imu, left, right, nothing = json.loads(out.stdout)
    assert imu == {
        "port": ports["imu"], "device": "3DM-GX1", "baud": 38400,
        "firmware": imu["firmware"], "serial": imu["serial"],
    }  # fmt: skip
    assert isinstance(imu["serial"], int) and imu["firmware"].count(".") == 2
    for report, node_id in ((left, 1), (right, 2)):
        assert (report["device"], report["baud"]) == ("EPOS", 115200)
        assert report["transaction_ms"] > 0  # its ReadObjects timed
        (node,) = report["nodes"]
        assert node["node_id"] == node_id
        assert node["hardware_version"] & 0xFFF0 == 0x6210  # EPOS 24/5
        assert set(node) == {
            "node_id", "hardware_version", "software_version", "serial", "statusword",
        }  # fmt: skip
        assert DriveState(node["statusword"] & 0x417F) is DriveState.SWITCH_ON_DISABLED
    assert left["nodes"][0]["serial"] != right["nodes"][0]["serial"]
    assert nothing == {"port": bare, "device": None, "baud": None}

    cfg = configuration.load(tmp_path / "robot.toml", {"loop": {}, "imu": {}, "drives": {}})
    assert (cfg.imu.port, cfg.imu.baud) == (ports["imu"], 38400)
    assert (cfg.drives.left_port, cfg.drives.right_port) == (ports["left"], ports["right"])
    assert cfg.drives.gateway_port is None and not cfg.emulated


def test_probe_finds_a_gateway_and_devices_at_other_bauds(emulate, tmp_path):
    ports = emulate("--gateway", "--baud-drives", "38400", "--baud-imu", "115200")
    out = twip_hil(
        "probe", ports["imu"], ports["drives"], "--nodes", "1-3",
        "--write-config", str(tmp_path / "robot.toml"),
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert f"{ports['imu']}: 3DM-GX1 at 115200 baud" in out.stdout
    assert f"{ports['drives']}: EPOS at 38400 baud, node 1: hardware 0x6210" in out.stdout
    assert "; node 2: hardware 0x6210" in out.stdout and "node 3" not in out.stdout
    cfg = configuration.load(tmp_path / "robot.toml")
    d = cfg.drives
    assert (d.gateway_port, d.baud, d.left_node, d.right_node) == (ports["drives"], 38400, 1, 2)
    assert (cfg.imu.port, cfg.imu.baud) == (ports["imu"], 115200)
    # Four transactions a cycle on one line at 38400: below what its bytes alone allow,
    # with the documented handshake (pipelining cannot make 100 Hz possible there either).
    wire_only = budget.line_rates(gateway=True, baud=38400)
    assert 1 <= cfg.loop.rate_hz <= budget.round_down_hz(wire_only.documented_hz)
    assert wire_only.pipelined_hz < 100 and d.pipeline is False


def test_write_config_keeps_an_existing_file_unless_force(emulate, tmp_path):
    ports = emulate()
    path = tmp_path / "robot.toml"
    path.write_text("# mine\n")
    lines = ports["imu"], ports["left"], ports["right"]
    kept = twip_hil("probe", *lines, "--write-config", str(path))
    assert kept.returncode == 2 and kept.stdout == ""  # refused before probing
    assert kept.stderr == f"twip-hil probe: {path} exists: give --force to replace it\n"
    assert path.read_text() == "# mine\n"

    nothing = twip_hil("probe", ports["imu"], "--write-config", str(path), "--force")
    assert nothing.returncode == 1 and "no config written: found 0 EPOS lines" in nothing.stderr
    assert path.read_text() == "# mine\n"  # a failed probe leaves it

    replaced = twip_hil("probe", *lines, "--write-config", str(path), "--force")
    assert replaced.returncode == 0, replaced.stderr
    assert configuration.load(path).imu.port == ports["imu"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot.toml"]


def test_probe_only_reads(monkeypatch):
    """Device side: no drive is written to, and both stay as they powered on."""
    writes = []
    original = EmulatedDrive.write_object

    def spy(self, index, subindex, data, now):
        writes.append((self.node_id, hex(index), subindex))
        return original(self, index, subindex, data, now)

    monkeypatch.setattr(EmulatedDrive, "write_object", spy)
    robot = build(EmulatedOptions(), TwipParams(), RealClock(), baud_imu=38400, baud_drives=115200)
    assert isinstance(robot, EmulatedRobot)
    with robot:
        reports = probing.probe([robot.ports["left"], robot.ports["right"]], nodes=(1, 2))
    assert [r.device for r in reports] == ["EPOS", "EPOS"]
    assert writes == []
    assert robot.left.state is robot.right.state is DriveState.SWITCH_ON_DISABLED


def test_probe_bad_input(tmp_path):
    out = twip_hil("probe", "--nodes", "0-3")
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "1..127" in out.stderr
    out = twip_hil("probe", str(tmp_path / "no-such-tty"), "--json")
    assert out.returncode == 1 and "could not open" in out.stderr
    (report,) = json.loads(out.stdout)
    assert report["device"] is None and "cannot open" in report["error"]
    nowhere = tmp_path / "usb" / "robot.toml"
    out = twip_hil("probe", str(tmp_path / "no-such-tty"), "--write-config", str(nowhere))
    assert out.returncode == 2 and out.stdout == "" and not nowhere.parent.exists()
    assert out.stderr == f"twip-hil probe: cannot write {nowhere}: no directory {nowhere.parent}\n"


def test_roles_that_cannot_be_told_write_no_config():
    imu = probing.PortReport("/dev/a", "3DM-GX1", 38400, "3.1.05", 7)
    node = probing.NodeInfo(1, 0x6210, 0x2033, 1, 0x140)
    both_node_1 = [probing.PortReport(p, "EPOS", 115200, nodes=[node]) for p in ("/b", "/c")]
    with pytest.raises(probing.RolesUnclear, match="node ids"):
        probing.config_toml([imu, *both_node_1])
    with pytest.raises(probing.RolesUnclear, match="IMU"):
        probing.config_toml(both_node_1)


def _written(reports, tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(probing.config_toml(reports))
    return configuration.load(path), path.read_text()


IMU_REPORT = probing.PortReport("/dev/a", "3DM-GX1", 38400, "3.1.05", 7)
NODES = [probing.NodeInfo(n, 0x6210, 0x2033, n, 0x140) for n in (1, 2)]


def test_the_config_for_a_gateway_holds_its_rate_by_the_timed_turns(tmp_path):
    """A gateway whose ReadObject took 2.5 ms: each turn 0.17 ms beyond its wire time, so 12
    turns a cycle need 10.3 ms, which 60 % of a 17.1 ms period holds: 58 Hz, written 55."""
    gateway = probing.PortReport("/dev/b", "EPOS", 115200, nodes=NODES, transaction_ms=2.5)
    cfg, text = _written([IMU_REPORT, gateway], tmp_path)
    turn_s = budget.allowance_s(0.0025, 115200)
    rates = budget.line_rates(gateway=True, baud=115200, allowance_s=turn_s)
    assert (cfg.loop.rate_hz, cfg.drives.pipeline) == budget.choose(rates, 100.0) == (55.0, False)
    assert "holds 55 Hz with the documented handshake, 70 Hz with pipelined requests" in text


def test_the_config_pipelines_where_only_that_makes_the_rate_possible(tmp_path):
    """Drives on lines of their own through 1 ms adapters: a ReadObject takes 4 ms (three
    turns, two of them a timer each, one two): the documented handshake holds 74 Hz."""
    lines = [
        probing.PortReport(port, "EPOS", 115200, nodes=[node], transaction_ms=4.0)
        for port, node in zip(("/dev/b", "/dev/c"), NODES, strict=True)
    ]
    cfg, text = _written([IMU_REPORT, *lines], tmp_path)
    assert (cfg.loop.rate_hz, cfg.drives.pipeline) == (100.0, True)
    assert "pipeline = false, rate_hz = 70" in text


def test_an_epos_behind_a_slow_adapter_is_flagged_with_the_rates_it_holds():
    report = probing.PortReport("/dev/ttyUSB1", "EPOS", 115200, nodes=NODES[:1])
    assert "warning" not in report.line()
    report.latency_timer_ms = 16
    head, warning = report.line().split("\n")
    assert head.startswith("/dev/ttyUSB1: EPOS at 115200 baud, node 1")
    assert warning.startswith("  warning: /dev/ttyUSB1: its USB adapter's 16 ms latency timer")
    assert "holds 6 Hz with the documented handshake, 18 Hz pipelined" in warning
    assert report.to_json()["latency_timer_ms"] == 16


def test_ports_lists_what_pyserial_finds():
    out = twip_hil("ports", "--json")
    assert out.returncode == 0
    listed = json.loads(out.stdout)
    from serial.tools import list_ports

    assert [p["device"] for p in listed] == sorted(p.device for p in list_ports.comports())
