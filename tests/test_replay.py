"""replay and recover: the summary, --verify, salvage of cut and killed logs, bad input."""

import dataclasses
import itertools
import json
import math
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from conftest import twip_hil_cli
from doubles import ScriptedPort
from mcap.reader import make_reader
from mcap.writer import Writer

from protocols import epos
from twip_hil.clock import SimClock
from twip_hil.control.controller import HInfWeights, make_controller
from twip_hil.control.model import TwipParams
from twip_hil.record.logread import read_log
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.recorder import Recorder
from twip_hil.record.replay import csv_name
from twip_hil.record.summary import summarize
from twip_hil.sim import Push, SimConfig, simulate

CLI = [sys.executable, "-m", "twip_hil"]


def simulated_log(path: Path, recorder_cls=Recorder, **changes):
    """A sim run recorded through ``recorder_cls``, with the run metadata replay needs."""
    config = SimConfig(
        **{"theta0_deg": 20.0, "duration_s": 3.0, "scenario": None, **changes}
    )  # fmt: skip
    params, weights = TwipParams(), HInfWeights()
    clock = SimClock()
    metadata = RunMetadata(
        command_line="test",
        params=dataclasses.asdict(params),
        weights=dataclasses.asdict(weights),
        controller=config.controller,
        rate_hz=config.rate_hz,
    )
    with recorder_cls(path, clock, metadata) as rec:
        controller = make_controller(config.controller, params, weights)
        trace = simulate(params, controller, config, recorder=rec, clock=clock)
    return trace


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "sim.mcap"
    trace = simulated_log(path, pushes=(Push(1.5, 6.0, 0.2),))
    return path, trace


def _emulated_run(directory: Path, clock: str) -> Path:
    path = directory / f"run-{clock}.mcap"
    out = subprocess.run(
        [*CLI, "run", "--clock", clock, "--duration", "0.5", "--log", str(path), "--json"],
        capture_output=True, text=True, timeout=60, cwd=directory,
    )  # fmt: skip
    assert out.returncode in (0, 1), out.stderr
    assert path.exists(), out.stderr
    return path


@pytest.fixture(scope="module")
def run_logs(tmp_path_factory):
    """Logs of the emulated robot over ptys: every serial byte, IMU samples, drive traffic."""
    directory = tmp_path_factory.mktemp("run")
    return [_emulated_run(directory, clock) for clock in ("sim", "real")]


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=60)


def copy_log(src: Path, dst: Path, message=None, metadata=None) -> None:
    """Copy a log, each message through ``message(topic, log_time_ns, data) -> (topic,
    data)`` and each metadata record through ``metadata(name, fields) -> fields``."""
    with src.open("rb") as fh, dst.open("wb") as out:
        reader, writer = make_reader(fh), Writer(out)
        writer.start()
        for record in reader.iter_metadata():
            fields = dict(record.metadata)
            writer.add_metadata(record.name, metadata(record.name, fields) if metadata else fields)
        schemas, channels = {}, {}
        for schema, channel, record in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            topic, data = channel.topic, record.data
            if message is not None:
                topic, data = message(topic, record.log_time, data)
            if topic not in channels:
                channels[topic] = writer.register_channel(
                    topic, channel.message_encoding, schemas[schema.id]
                )
            writer.add_message(
                channels[topic], record.log_time, data, record.publish_time, record.sequence
            )
        writer.finish()


def rewrite(src: Path, dst: Path, topic: str, index: int, change) -> None:
    """Copy a log with the ``index``-th message on ``topic`` changed by ``change(dict)``."""
    seen = itertools.count()

    def changed(on: str, _log_time_ns: int, data: bytes) -> tuple[str, bytes]:
        if on == topic and next(seen) == index:
            decoded = json.loads(data)
            change(decoded)
            data = json.dumps(decoded).encode()
        return on, data

    copy_log(src, dst, changed)


# -- the summary -----------------------------------------------------------------------------


def test_the_summary_follows_the_recorded_run(sim_log):
    path, trace = sim_log
    summary = summarize(path)
    n = len(trace.t_s)
    assert n == 300 and summary["cycles"] == n
    assert summary["rate_hz"] == 100.0 and summary["duration_s"] == pytest.approx(3.0)
    assert summary["period_us"] == {"p50": 10000.0, "p99": 10000.0, "max": 10000.0}
    assert summary["overruns"] == 0
    theta_deg = [math.degrees(v) for v in trace.theta_rad]
    assert summary["theta_deg"] == {
        "initial": theta_deg[0],
        "final": theta_deg[-1],
        "max_abs": max(abs(v) for v in theta_deg),
    }
    outside = [i for i, v in enumerate(theta_deg) if abs(v) >= 2.0]
    assert summary["settling_time_s"] == pytest.approx(trace.t_s[outside[-1] + 1])
    assert summary["settling_time_s"] > 1.5  # the push at 1.5 s tipped it out again
    saturated = sum(a != s for a, s in zip(trace.tau_asked_Nm, trace.tau_Nm, strict=True))
    assert summary["tau_Nm"] == {
        "max_abs": max(abs(v) for v in trace.tau_Nm),
        "saturated_fraction": saturated / n,
    }
    assert summary["phi_dot_final_rad_s"] == trace.phi_dot_rad_s[-1]
    assert summary["channels"] == {"/control": n, "/events": 1, "/loop": n, "/plant/truth": n}
    assert summary["serial_errors"] == {} and summary["faults"] == []


def test_a_fall_is_a_fault_and_never_settles(tmp_path):
    trace = simulated_log(tmp_path / "fall.mcap", pushes=(Push(0.5, 30.0, 0.5),))
    assert trace.fault is not None
    summary = summarize(tmp_path / "fall.mcap")
    assert summary["settling_time_s"] is None
    assert [f["message"] for f in summary["faults"]] == [trace.fault]


def test_replay_json_prints_exactly_the_summary(sim_log):
    path, _ = sim_log
    out = cli("replay", "--json", str(path))
    assert out.returncode == 0 and out.stderr == ""
    assert json.loads(out.stdout) == summarize(path)
    text = cli("replay", str(path))
    assert text.returncode == 0
    for expected in ("/control", "twip_hil.Control", "100.00 Hz", "loop timing", "faults:"):
        assert expected in text.stdout


def test_serial_errors_are_counted_per_role(tmp_path):
    clock = SimClock()
    with Recorder(tmp_path / "x.mcap", clock, RunMetadata(rate_hz=100.0)) as rec:
        rec.tap(type("P", (), {"read": lambda self, n=1: b"\x00"})(), "left").read()
        rec.event("warning", "serial_error/imu", "bad checksum")
        rec.event("warning", "serial_error/imu", "bad checksum")
        rec.event("error", "fault", "imu: no new sample")
    summary = summarize(tmp_path / "x.mcap")
    assert summary["serial_errors"] == {"imu": 2, "left": 0}
    assert summary["faults"] == [{"t_s": 0.0, "message": "imu: no new sample"}]


def test_a_window_limits_every_figure(sim_log):
    path, _ = sim_log
    out = cli("replay", "--json", "--start", "1", "--end", "2", str(path))
    window = json.loads(out.stdout)
    assert window["cycles"] == 100 and window["duration_s"] == pytest.approx(1.0)
    assert window["channels"] == {"/control": 100, "/events": 1, "/loop": 100, "/plant/truth": 100}
    bad = cli("replay", "--start", "2", "--end", "1", str(path))
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1


# -- verify ----------------------------------------------------------------------------------


def test_verify_passes_on_a_simulated_log(sim_log, capsys):
    assert twip_hil_cli("replay", sim_log[0], "--verify") == 0
    assert "verify: /control: 300 torques recomputed bit for bit (hinf)" in capsys.readouterr().out


class NudgingRecorder(Recorder):
    """Records the 50th /control torque one ulp off: what a logging bug would look like."""

    def write(self, topic, message, t_s=None):
        if topic == "/control":
            self.controls = getattr(self, "controls", 0) + 1
            if self.controls == 50:
                message = {**message, "tau_asked_Nm": math.nextafter(message["tau_asked_Nm"], 0)}
        super().write(topic, message, t_s)


def test_verify_names_the_first_altered_torque(tmp_path):
    path = tmp_path / "nudged.mcap"
    simulated_log(path, recorder_cls=NudgingRecorder)
    out = cli("replay", "--verify", str(path))
    assert out.returncode == 1
    assert out.stderr.count("\n") == 1
    assert "verify failed: /control at t = 0.490000 s: tau_asked_Nm logged" in out.stderr
    logged, recomputed = out.stderr.split("logged ")[1].split(", recomputed ")
    assert math.nextafter(float(recomputed), 0) == float(logged)


def test_verify_passes_on_emulated_runs(run_logs, capsys):
    for path in run_logs:
        assert twip_hil_cli("replay", path, "--verify") == 0, capsys.readouterr().err
        out = capsys.readouterr().out
        for check in ("verify: /imu: ", "verify: /drive/left: ", "verify: /drive/right: "):
            assert check in out
        assert "torques recomputed bit for bit" in out


def test_verify_checks_a_drive_on_two_lines_against_both(run_logs, tmp_path, capsys):
    """A gateway line beside the right drive's own (a log ``run`` does not write: its config
    refuses the pair): half-way, the right drive's traffic moves to the gateway line, where
    the config makes it node 0. Each of its messages is checked against both lines."""
    src = run_logs[0]  # the sim clock's
    with src.open("rb") as fh:
        times = [m.log_time for _, _, m in make_reader(fh).iter_messages(["/control"])]
    half_ns = times[len(times) // 2]

    def moved(topic: str, log_time_ns: int, data: bytes) -> tuple[str, bytes]:
        if topic.startswith("/serial/right/") and log_time_ns >= half_ns:
            topic = topic.replace("/serial/right/", "/serial/drives/")
        return topic, data

    def right_at_node_0(name: str, fields: dict) -> dict:
        if "config" in fields:
            config = json.loads(fields["config"])
            config["drives"]["right_node"] = 0
            fields["config"] = json.dumps(config)
        return fields

    split = tmp_path / "split.mcap"
    copy_log(src, split, moved, right_at_node_0)
    assert {"/serial/drives/tx", "/serial/right/tx"} <= set(read_log(split).raw)
    assert twip_hil_cli("replay", split, "--verify") == 0, capsys.readouterr().err
    assert "verify: /drive/right: " in capsys.readouterr().out
    # The control: without the gateway line's half, the right drive's later values are missing.
    halved = tmp_path / "halved.mcap"
    copy_log(split, halved, lambda t, _ns, d: (t.replace("/serial/drives/", "/elsewhere/"), d))
    assert twip_hil_cli("replay", halved, "--verify") == 1
    assert "/drive/right" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("topic", "change", "expected"),
    [
        ("/imu", lambda m: m.update(pitch_rad=m["pitch_rad"] + 1e-9), "pitch_rad vs /serial/imu"),
        ("/drive/right/command", lambda m: m.update(current_mA=m["current_mA"] + 1), "current_mA"),
        ("/drive/left/state", lambda m: m.update(velocity_rpm=m["velocity_rpm"] - 1), "velocity"),
        ("/control", lambda m: m.update(tau_asked_Nm=m["tau_asked_Nm"] * 1.5), "tau_asked_Nm"),
    ],
)
def test_verify_catches_an_altered_decoded_topic(
    run_logs, tmp_path, capsys, topic, change, expected
):
    altered = tmp_path / "altered.mcap"
    rewrite(run_logs[0], altered, topic, 11, change)  # cycle 10 reads a statusword, not velocity
    assert twip_hil_cli("replay", altered, "--verify") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"verify failed: {topic} at t = " in err[0] and expected in err[0]


def test_verify_reports_the_same_first_mismatch_on_one_core_or_several(
    run_logs, tmp_path, monkeypatch
):
    """The IMU, drive and controller checks run in forked processes: the report, and the
    first mismatch in the order IMU, drives, controller, do not depend on it."""
    from twip_hil.record import forked
    from twip_hil.record.verify import verify

    torque = tmp_path / "torque.mcap"
    rewrite(run_logs[0], torque, "/control", 20, lambda m: m.update(tau_asked_Nm=0.5))
    both = tmp_path / "both.mcap"
    rewrite(torque, both, "/drive/left/command", 30, lambda m: m.update(current_mA=12345))
    results = {}
    for cores in (1, 3):
        monkeypatch.setattr(forked, "usable_cores", lambda cores=cores: cores)
        results[cores] = [verify(read_log(p)) for p in (run_logs[0], torque, both)]
    assert results[1] == results[3]
    whole, one, two = results[3]
    assert whole.mismatch is None and len(whole.checks) == 4
    assert one.mismatch.topic == "/control"
    assert two.mismatch.topic == "/drive/left/command" and two.mismatch.logged == 12345


def epos_log(
    path: Path, *, slow_ready_ack_cycle=None, garbled_cycle=None, report_error=True, config=True
):
    """Five cycles of a left drive: the byte-level handshakes (setpoint, velocity) through a
    tap, then /drive/left/command and state, as the loop records them. The frame timeout is
    first set to 20 ms (and so configured, unless not ``config``); optionally one cycle's
    ready-ack comes 30 ms late (the drive is slow), or one cycle's velocity response is
    garbled (and the loop reports it)."""
    clock = SimClock()
    drives = {"drives": {"frame_timeout_ms": 20}}
    metadata = RunMetadata(rate_hz=100.0, config=drives if config else None)
    with Recorder(path, clock, metadata) as rec:
        raw = ScriptedPort()
        port = rec.tap(raw, "left")

        def transaction(request, response, *, late=False, garble=False) -> None:
            frame, answer = request.encode(), response.encode()
            port.write(frame[:1])
            if late:
                clock.sleep_until(clock.now() + 0.030)
            raw.feed(b"O")
            port.read()
            port.write(frame[1:])
            raw.feed(b"O" + answer[:1])
            port.read()
            port.write(b"O")
            raw.feed(answer[1:-1] + bytes([answer[-1] ^ 0xFF]) if garble else answer[1:])
            port.read()
            port.write(b"O")

        transaction(epos.RS232_FRAME_TIMEOUT.write(20, 0), epos.WriteObjectResponse(0))
        for k in range(5):
            clock.sleep_until(0.01 * (k + 1))
            t = clock.now()
            current, rpm = 100 * k - 200, 7 * k - 3
            setpoint = epos.CURRENT_SETTING.write(current, 0)
            transaction(setpoint, epos.WriteObjectResponse(0), late=k == slow_ready_ack_cycle)
            velocity = epos.ReadObjectResponse(0, rpm.to_bytes(4, "little", signed=True))
            transaction(epos.VELOCITY_ACTUAL.read(0), velocity, garble=k == garbled_cycle)
            if k == garbled_cycle and report_error:
                rec.event("warning", "serial_error/left", "ReadObject 0x606C: bad CRC")
            rec.write("/drive/left/command", {"current_mA": current}, t)
            rec.write(
                "/drive/left/state",
                {"velocity_rpm": rpm},
                t,
            )


def test_verify_decodes_a_slow_drive_on_its_own_clock(tmp_path, capsys):
    epos_log(tmp_path / "slow.mcap", slow_ready_ack_cycle=2)
    assert twip_hil_cli("replay", tmp_path / "slow.mcap", "--verify") == 0
    assert "verify: /drive/left: 10 setpoints, velocities and statuswords equal to the EPOS" in (
        capsys.readouterr().out
    )


def test_verify_allows_an_undecodable_frame_only_beside_a_reported_line_error(tmp_path, capsys):
    epos_log(tmp_path / "reported.mcap", garbled_cycle=3)
    assert twip_hil_cli("replay", tmp_path / "reported.mcap", "--verify") == 0
    out = capsys.readouterr().out
    assert "9 setpoints, velocities and statuswords equal" in out
    assert "; 1 beside reported line errors undecodable" in out
    epos_log(tmp_path / "silent.mcap", garbled_cycle=3, report_error=False)
    assert twip_hil_cli("replay", tmp_path / "silent.mcap", "--verify") == 1
    err = capsys.readouterr().err
    assert "/drive/left/state at t = 0.040000 s: velocity_rpm vs /serial/left logged 18" in err
    assert err.strip().endswith("decoded None")


def test_verify_refuses_a_reported_line_error_without_the_frame_timeout_to_judge_it(
    tmp_path, capsys
):
    """The window in which a reported error excuses an undecodable frame is the configured
    frame timeout and two periods: a log without it says so (it was taken as 50 ms)."""
    epos_log(tmp_path / "bare.mcap", garbled_cycle=3, config=False)
    assert twip_hil_cli("replay", tmp_path / "bare.mcap", "--verify") == 2
    err = capsys.readouterr().err
    assert err == (
        "twip-hil replay: bare.mcap: the run metadata has no config.drives.frame_timeout_ms\n"
    )
    epos_log(tmp_path / "clean.mcap", config=False)  # no line error: nothing to judge
    assert twip_hil_cli("replay", tmp_path / "clean.mcap", "--verify") == 0


# -- bad input -------------------------------------------------------------------------------


def _foreign_mcap(path: Path) -> None:
    with path.open("wb") as fh:
        writer = Writer(fh)
        writer.start()
        schema = writer.register_schema("Image", "jsonschema", b"{}")
        channel = writer.register_channel("/camera", "json", schema)
        writer.add_message(channel, 1, b"{}", 1)
        writer.finish()


@pytest.mark.parametrize(
    ("name", "make", "message"),
    [
        ("empty.mcap", lambda p: p.write_bytes(b""), "empty file"),
        ("text.mcap", lambda p: p.write_text("hello\n" * 50), "not an MCAP file"),
        ("garbage.mcap", lambda p: p.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 8), "MCAP"),
        ("foreign.mcap", _foreign_mcap, "not a twip-hil log"),
        ("missing.mcap", lambda p: None, "No such file"),
        ("dir.mcap", lambda p: p.mkdir(), "cannot read"),
    ],
)
def test_unusable_files_get_one_line_and_exit_2(tmp_path, name, make, message):
    path = tmp_path / name
    make(path)
    out = cli("replay", str(path))
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and message in out.stderr
    assert "Traceback" not in out.stderr and out.stdout == ""


# -- cut, damaged and killed logs ------------------------------------------------------------


def _chunks(path: Path):
    with path.open("rb") as fh:
        return make_reader(fh).get_summary().chunk_indexes


def test_a_cut_log_is_replayed_up_to_its_last_complete_chunk(sim_log, tmp_path, capsys):
    path, _ = sim_log
    data = path.read_bytes()
    full = summarize(path)
    chunks = _chunks(path)
    assert len(chunks) >= 4
    cycles = []
    for i in (1, 2, 3):  # cut half way through chunk i: chunks 0 .. i-1 survive
        cut = tmp_path / f"cut{i}.mcap.active"
        cut.write_bytes(data[: chunks[i].chunk_start_offset + chunks[i].chunk_length // 2])
        assert twip_hil_cli("replay", cut, "--json") == 0
        captured = capsys.readouterr()
        assert "unfinished log" in captured.err and "the file ends inside a record" in captured.err
        salvaged = json.loads(captured.out)
        end_ns = chunks[i - 1].message_end_time
        assert read_log(cut).end_ns == end_ns
        cycles.append(salvaged["cycles"])

        assert twip_hil_cli("recover", cut) == 3
        assert "records were dropped" in capsys.readouterr().out
        recovered = tmp_path / f"cut{i}.mcap"
        assert summarize(recovered) == salvaged
        assert read_log(recovered).notice() is None
    assert 0 < cycles[0] < cycles[1] < cycles[2] < full["cycles"]


def test_a_log_cut_between_chunks_loses_nothing(sim_log, tmp_path, capsys):
    path, _ = sim_log
    chunks = _chunks(path)
    cut = tmp_path / "between.mcap.active"
    cut.write_bytes(path.read_bytes()[: chunks[2].chunk_start_offset])  # after chunk 1's indexes
    assert twip_hil_cli("recover", cut) == 0
    assert "nothing in the file lost" in capsys.readouterr().out
    assert read_log(tmp_path / "between.mcap").end_ns == chunks[1].message_end_time


def test_a_log_cut_in_its_summary_section_loses_nothing(sim_log, tmp_path, capsys):
    path, _ = sim_log
    cut = tmp_path / "tail.mcap"
    cut.write_bytes(path.read_bytes()[:-30])
    assert twip_hil_cli("recover", cut) == 0
    assert "no message lost" in capsys.readouterr().err
    assert summarize(tmp_path / "tail.recovered.mcap") == summarize(path)


def test_a_damaged_chunk_is_skipped_and_reported(sim_log, tmp_path, capsys):
    path, _ = sim_log
    log = read_log(path)
    with path.open("rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) >= 3
    data = bytearray(path.read_bytes())
    middle = chunks[1]
    data[middle.chunk_start_offset + middle.chunk_length - 10] ^= 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    assert twip_hil_cli("replay", damaged, "--json") == 0
    captured = capsys.readouterr()
    assert "a damaged chunk skipped" in captured.err
    assert json.loads(captured.out)["cycles"] < log.counts["/loop"]
    assert twip_hil_cli("recover", damaged) == 3


def test_recover_exit_codes(sim_log, tmp_path, capsys):
    path, _ = sim_log
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(path.read_bytes())
    assert twip_hil_cli("recover", copy) == 0
    assert summarize(tmp_path / "copy.recovered.mcap") == summarize(path)
    assert twip_hil_cli("recover", copy) == 2  # the output exists now
    header_only = tmp_path / "early.mcap.active"
    header_only.write_bytes(path.read_bytes()[:600])
    assert twip_hil_cli("recover", header_only) == 1
    text = tmp_path / "notes.txt"
    text.write_text("not a log")
    assert twip_hil_cli("recover", text) == 1
    err = capsys.readouterr().err
    assert "exists" in err and "nothing could be recovered" in err
    assert not (tmp_path / "early.mcap").exists()


KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, sys.argv[2])  # the tests' own modules
    from doubles import ScriptedPort
    from twip_hil.clock import RealClock
    from twip_hil.record.metadata import RunMetadata
    from twip_hil.record.recorder import Recorder
    clock = RealClock()
    rec = Recorder(sys.argv[1], clock, RunMetadata(rate_hz=100.0))
    ports = {role: rec.tap(ScriptedPort(repeat=bytes(range(23))), role)
             for role in ("imu", "left", "right")}
    k = 0
    while True:
        t = clock.now()
        rec.write("/imu", {"roll_rad": 0.0, "pitch_rad": 0.1, "yaw_rad": 0.0,
                           "accel_mps2": [0.0, 0.0, -9.8], "rate_rad_s": [0.0, 0.0, 0.0],
                           "timer_ticks": k})
        for side in ("left", "right"):
            rec.write(f"/drive/{side}/command", {"current_mA": k})
            rec.write(f"/drive/{side}/state",
                      {"velocity_rpm": k, "statusword": 0x637})
        for role in ("imu", "left", "right"):
            ports[role].write(b"\\x10\\x01")
            ports[role].read(23)
        rec.write("/control", {"theta_rad": 0.1, "theta_dot_rad_s": 0.0, "phi_dot_rad_s": 0.0,
                               "phi_dot_ref_rad_s": 0.0, "tau_asked_Nm": 1.0,
                               "tau_sent_Nm": 1.0, "controller": "hinf", "terms": {}}, t)
        rec.write("/loop", {"cycle": k, "period_us": 1e4, "compute_us": 1.0, "io_us": 1.0,
                            "overrun": False, "missed": 0}, t)
        print(rec.log_time_ns(clock.now()), flush=True)  # no message of this cycle is later
        k += 1
        clock.sleep_until(t + 0.01)
    """
)


def test_a_sigkilled_recording_loses_at_most_the_last_second(tmp_path, capsys):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED_WRITER, str(path), str(Path(__file__).parent)],
        stdout=subprocess.PIPE,
        text=True,
    )
    # 250 cycles written (2.5 s at 100 Hz on a quiet machine; counted, not waited for)
    printed_ns = [int(proc.stdout.readline()) for _ in range(250)]
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    printed_ns += map(int, proc.stdout.read().split())
    last_written_ns = printed_ns[-1]
    active = tmp_path / "killed.mcap.active"
    assert active.exists() and not path.exists()

    assert twip_hil_cli("replay", active, "--json") == 0
    captured = capsys.readouterr()
    assert "unfinished log" in captured.err
    salvaged = json.loads(captured.out)
    log = read_log(active)
    lost_s = (last_written_ns - log.end_ns) / 1e9
    kept = sum(ns <= log.end_ns for ns in printed_ns)  # cycles written before the log's end
    assert kept > 0 and salvaged["cycles"] >= kept and 0 <= lost_s <= 1.1

    code = twip_hil_cli("recover", active)
    assert code == (3 if log.report.lost else 0)
    with path.open("rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary().statistics.message_count == sum(log.counts.values())
    assert read_log(path).notice() is None and summarize(path) == salvaged


# -- export, plot, counterfactual ------------------------------------------------------------


def test_csv_has_one_file_per_topic_with_flattened_fields(run_logs, tmp_path, capsys):
    path = run_logs[0]
    log = read_log(path)
    assert twip_hil_cli("replay", path, "--csv", tmp_path / "csv") == 0
    files = sorted(p.name for p in (tmp_path / "csv").iterdir())
    assert files == sorted(csv_name(t) for t in log.counts)
    imu = (tmp_path / "csv" / "imu.csv").read_text().splitlines()
    assert imu[0].split(",")[:3] == ["t_s", "roll_rad", "pitch_rad"]
    assert "accel_mps2.0" in imu[0] and "rate_rad_s.2" in imu[0]
    assert len(imu) == 1 + log.counts["/imu"]


def test_csv_into_a_directory_whose_parent_is_missing_is_refused(run_logs, tmp_path, capsys):
    """A typo in --csv's path must not grow a tree of directories."""
    target = tmp_path / "typo" / "csv"
    assert twip_hil_cli("replay", run_logs[0], "--csv", target) == 2
    assert "no directory" in capsys.readouterr().err
    assert not (tmp_path / "typo").exists()


def test_plot_draws_the_panels(sim_log, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    out = tmp_path / "panels.png"
    assert twip_hil_cli("replay", sim_log[0], "--plot", out, "--weights", "w2r=10") == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_counterfactual_tunings_on_the_recorded_inputs(sim_log, capsys):
    path, _ = sim_log
    assert twip_hil_cli("replay", path, "--json", "--weights", "gamma=5") == 0
    same = json.loads(capsys.readouterr().out)["counterfactual"]
    assert same["difference_from_recorded_Nm"] == {"rms": 0.0, "max_abs": 0.0}
    assert twip_hil_cli("replay", path, "--json", "--weights", "w2r=10,w1r=3") == 0
    other = json.loads(capsys.readouterr().out)["counterfactual"]
    assert other["weights"]["w2r"] == 10.0 and other["weights"]["w1r"] == 3.0
    assert other["difference_from_recorded_Nm"]["rms"] > 0.01
    assert twip_hil_cli("replay", path, "--controller", "lqr") == 0
    assert "counterfactual: lqr on the 300 logged inputs" in capsys.readouterr().out
    assert twip_hil_cli("replay", path, "--weights", "nope=1") == 2
    assert twip_hil_cli("replay", path, "--weights", "w2r") == 2
    assert twip_hil_cli("replay", path, "--controller", "pid") == 2
    assert capsys.readouterr().err.count("\n") == 3


# -- damaged logs: the summary section's channels, counts and chunk offsets are used ---------


@pytest.fixture(scope="module")
def long_run_log(tmp_path_factory):
    """3 s of the emulated robot on the simulated clock: about 15 chunks, serial traffic."""
    directory = tmp_path_factory.mktemp("long")
    path = directory / "run.mcap"
    out = subprocess.run(
        [*CLI, "run", "--clock", "sim", "--duration", "3", "--log", str(path), "--json"],
        capture_output=True, text=True, timeout=60, cwd=directory,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    return path


def _damaged_copy(path: Path, out: Path, chunk: int, at: int) -> tuple[Path, object]:
    """Copy ``path`` with one bit flipped ``at`` bytes into its ``chunk``-th chunk record
    (negative: from the chunk's end)."""
    chunks = _chunks(path)
    index = chunks[chunk]
    data = bytearray(path.read_bytes())
    data[index.chunk_start_offset + (at if at >= 0 else index.chunk_length + at)] ^= 0x10
    out.write_bytes(bytes(data))
    return out, index


def test_a_bit_flip_in_the_first_chunk_keeps_every_other_chunk(sim_log, tmp_path, capsys):
    path, _ = sim_log
    full = read_log(path)
    damaged, first = _damaged_copy(path, tmp_path / "first.mcap", 0, -10)
    assert twip_hil_cli("replay", damaged, "--json") == 0
    captured = capsys.readouterr()
    start_s = (first.message_start_time - full.start_ns) / 1e9
    end_s = (first.message_end_time - full.start_ns) / 1e9
    assert f"a damaged chunk skipped ({start_s:.3f}-{end_s:.3f} s)" in captured.err
    assert "without their channel record" not in captured.err
    log = read_log(damaged)
    assert log.start_ns == full.start_ns  # times stay counted from the log start
    cycles = json.loads(captured.out)["cycles"]
    assert cycles == log.counts["/loop"] and 0.5 * full.counts["/loop"] < cycles
    assert sum(log.counts.values()) < sum(full.counts.values())
    assert twip_hil_cli("recover", damaged) == 3
    err = capsys.readouterr().err
    assert "without their channel record" not in err and "messages missing" in err
    recovered = read_log(tmp_path / "first.recovered.mcap")
    assert recovered.counts == log.counts


def test_a_broken_chunk_length_is_jumped_over_to_the_next_indexed_chunk(sim_log, tmp_path, capsys):
    path, _ = sim_log
    full = read_log(path)
    damaged, second = _damaged_copy(path, tmp_path / "length.mcap", 1, 8)  # length's top byte
    assert twip_hil_cli("replay", damaged, "--json") == 0
    err = capsys.readouterr().err
    at = second.chunk_start_offset
    assert f"damaged at byte {at}: read on from the next indexed record" in err
    log = read_log(damaged)
    assert log.end_ns == full.end_ns and sum(log.counts.values()) < sum(full.counts.values())
    assert twip_hil_cli("recover", damaged) == 3


def test_a_finished_log_cut_between_chunks_lost_records(sim_log, tmp_path, capsys):
    path, _ = sim_log
    chunks = _chunks(path)
    cut = tmp_path / "cut.mcap"  # no .active: its writer had finished it
    cut.write_bytes(path.read_bytes()[: chunks[2].chunk_start_offset])
    assert twip_hil_cli("recover", cut) == 3
    captured = capsys.readouterr()
    assert "a finished log cut short" in captured.err and "records were dropped" in captured.out


def test_verify_reports_a_skipped_chunk_as_damage_not_a_mismatch(long_run_log, tmp_path, capsys):
    codes = []
    for chunk in (2, 5):
        damaged, _ = _damaged_copy(long_run_log, tmp_path / f"d{chunk}.mcap", chunk, -100)
        codes.append(twip_hil_cli("replay", damaged, "--verify"))
        err = capsys.readouterr().err
        assert "verify failed" not in err
        if codes[-1] == 2:
            assert "verify cannot go past the damage at t = " in err
    assert twip_hil_cli("replay", long_run_log, "--verify") == 0
    assert 2 in codes  # the IMU stream split by a lost chunk no longer decodes as logged


def test_reading_draws_nothing_and_tells_its_progress_to_a_callback(sim_log, capsys):
    """The library reads; the command line decides what to draw (``readbar``)."""
    path, _ = sim_log
    seen = []
    read_log(path, progress=lambda done, total: seen.append((done, total)))
    size = path.stat().st_size
    assert seen[-1] == (size, size) and {total for _, total in seen} == {size}
    assert [done for done, _ in seen] == sorted(done for done, _ in seen)
    assert capsys.readouterr() == ("", "")


def test_a_long_log_is_read_in_bounded_memory(tmp_path):
    """Reading streams the file: the serial traffic that replay does not keep never sits in
    memory all at once (the whole file used to be read first)."""
    import os
    import tracemalloc

    path = tmp_path / "big.mcap"
    clock = SimClock()
    noise = type("Noise", (), {"read": lambda self, n=1: os.urandom(3000)})()  # incompressible
    with Recorder(path, clock, RunMetadata(rate_hz=100.0)) as rec:
        port = rec.tap(noise, "imu")
        for k in range(2000):
            clock.sleep_until(k * 0.01)
            port.read()
            rec.write("/loop", {"cycle": k, "period_us": 1e4, "compute_us": 1.0,
                                "io_us": 1.0, "overrun": False, "missed": 0})  # fmt: skip
    size = path.stat().st_size
    assert size > 5_000_000
    tracemalloc.start()
    log = read_log(path, topics=frozenset({"/loop"}))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert log.counts == {"/serial/imu/rx": 2000, "/loop": 2000}
    assert peak < size / 4, (peak, size)


def test_no_single_bit_flip_loses_the_channels_or_hides_a_loss(sim_log, tmp_path, capsys):
    """Wherever one bit flips, replay still reads every intact chunk (with their topics), and
    recover either loses nothing or says it lost records."""
    import random

    path, _ = sim_log
    data, full = path.read_bytes(), summarize(path)
    rng = random.Random(9)
    codes = []
    for i in range(60):
        flipped = bytearray(data)
        flipped[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        damaged = tmp_path / f"flip{i}.mcap"
        damaged.write_bytes(bytes(flipped))
        assert twip_hil_cli("replay", damaged, "--json") == 0
        err = capsys.readouterr().err
        assert "no messages" not in err and "without their channel record" not in err, err
        codes.append(twip_hil_cli("recover", damaged))
        capsys.readouterr()
        if codes[-1] == 0:
            assert summarize(tmp_path / f"flip{i}.recovered.mcap") == full
    assert set(codes) <= {0, 3} and 3 in codes


def test_an_unfinished_log_with_a_damaged_first_chunk_keeps_the_later_topics(tmp_path, capsys):
    """No summary section repeats the channel records of an unfinished log: the recorder's
    twip-hil.channels metadata, written outside the chunks, stands in for them."""
    path = tmp_path / "finished.mcap"
    simulated_log(path)
    chunks = _chunks(path)
    active = tmp_path / "crashed.mcap.active"  # as a crash leaves it: no summary section
    data = bytearray(path.read_bytes()[: chunks[-1].chunk_start_offset])
    first = chunks[0]
    data[first.chunk_start_offset + first.chunk_length - 10] ^= 0x10
    active.write_bytes(bytes(data))
    log = read_log(active)
    assert log.orphans == 0 and log.report.skipped_chunks
    assert set(log.counts) == {"/control", "/loop", "/plant/truth"}
    assert twip_hil_cli("recover", active) == 3
    err = capsys.readouterr().err
    assert "without their channel record" not in err and "a damaged chunk skipped" in err
    recovered = read_log(tmp_path / "crashed.mcap")
    assert recovered.counts == log.counts and recovered.notice() is None


def test_verify_passes_a_run_whose_line_drops_bytes(tmp_path):
    """A lost byte leaves a partial frame that holds the drive, and the passive decode, for
    the frame timeout: the messages nothing decodes beside the reported errors are counted,
    every decoded one still checked."""
    log = tmp_path / "drops.mcap"
    run = cli(
        "run", "--clock", "sim", "--duration", "3", "--fault", "left:drop=0.002",
        "--log", str(log), "--json",
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["serial_errors"]["left"] > 0  # the fault did bite
    checked = cli("replay", str(log), "--verify")
    assert checked.returncode == 0, checked.stderr
    assert "beside reported line errors undecodable" in checked.stdout
    assert "/drive/right: " in checked.stdout and "/control: " in checked.stdout
