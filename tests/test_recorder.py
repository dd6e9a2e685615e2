"""The MCAP recorder: contract topics and schemas, taps, flushing, closing on every path."""

import base64
import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from doubles import ScriptedPort
from mcap.reader import make_reader

from twip_hil.clock import RealClock, SimClock
from twip_hil.record.logread import LogError, read_log
from twip_hil.record.messages import event_category
from twip_hil.record.metadata import RUN_METADATA, RunMetadata
from twip_hil.record.recorder import LogPathError, Recorder
from twip_hil.record.schemas import SCHEMAS
from twip_hil.record.taps import decode_chunks

TESTS = Path(__file__).parent

MESSAGES = {
    "/imu": {
        "roll_rad": 0.01,
        "pitch_rad": -0.25,
        "yaw_rad": 3.0,
        "accel_mps2": [0.1, -0.2, -9.8],
        "rate_rad_s": [0.0, 0.5, -0.001],
        "timer_ticks": 4242,
    },
    "/drive/left/state": {"velocity_rpm": 1200, "statusword": 0x0637},
    "/drive/right/state": {"velocity_rpm": -1200, "current_mA": -350},
    "/drive/left/command": {"current_mA": 812},
    "/drive/right/command": {"current_mA": -812},
    "/control": {
        "theta_rad": -0.25,
        "theta_dot_rad_s": 0.5,
        "phi_dot_rad_s": 1.5,
        "phi_dot_ref_rad_s": 0.0,
        "tau_asked_Nm": 9.5,
        "tau_sent_Nm": 8.0,
        "controller": "hinf",
        "terms": {"KDsu": 1.25, "Gamma_su_Nm": -0.5},
    },
    "/loop": {
        "cycle": 7,
        "period_us": 10002.5,
        "compute_us": 41.0,
        "io_us": 3100.0,
        "overrun": False,
        "missed": 0,
        "wake_late_us": 35.5,
        "cpu_us": 180.0,
        "gc_in_cycle": 0,
    },
    "/plant/truth": {
        "phi_rad": 2.0,
        "theta_rad": -0.25,
        "phi_dot_rad_s": 1.5,
        "theta_dot_rad_s": 0.5,
        "tau_Nm": 8.0,
        "tau_push_Nm": 0.0,
    },
}
METADATA = RunMetadata(
    command_line="twip-hil sim",
    config={"loop": {"rate_hz": 100.0}},
    params={},
    weights={},
    controller="hinf",
    rate_hz=100.0,
)


def conforms(value, schema) -> bool:
    """The part of JSON Schema the recorder's schemas use."""
    kinds = schema.get("type")
    if kinds is not None:
        python = {
            "object": dict,
            "array": list,
            "string": str,
            "boolean": bool,
            "null": type(None),
            "integer": int,
            "number": (int, float),
        }
        kinds = [kinds] if isinstance(kinds, str) else kinds
        if isinstance(value, bool):
            if "boolean" not in kinds:
                return False
        elif not any(isinstance(value, python[k]) for k in kinds):
            return False
    if "const" in schema and value != schema["const"]:
        return False
    if "enum" in schema and value not in schema["enum"]:
        return False
    if "oneOf" in schema and sum(conforms(value, s) for s in schema["oneOf"]) != 1:
        return False
    if isinstance(value, dict):
        if any(key not in value for key in schema.get("required", ())):
            return False
        for key, item in value.items():
            sub = schema.get("properties", {}).get(key, schema.get("additionalProperties"))
            if isinstance(sub, dict) and not conforms(item, sub):
                return False
    if isinstance(value, list):
        if not schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", len(value)):
            return False
        if not all(conforms(item, schema.get("items", {})) for item in value):
            return False
    number = isinstance(value, int | float) and not isinstance(value, bool)
    return not number or schema.get("minimum", value) <= value <= schema.get("maximum", value)


def read_back(path: Path):
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        messages = [
            (schema, channel, message, json.loads(message.data))
            for schema, channel, message in reader.iter_messages()
        ]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return summary, messages, metadata


def test_every_topic_is_written_with_its_schema_and_read_back(tmp_path):
    clock = SimClock(start_s=5.0)
    path = tmp_path / "run.mcap"
    rec = Recorder(path, clock, METADATA)
    assert rec.active_path.exists() and not path.exists()
    for i, (topic, message) in enumerate(MESSAGES.items()):
        rec.write(topic, message, t_s=5.0 + 0.001 * i)
    clock.sleep_until(6.0)
    rec.event("error", "fault", "tilt beyond the limit")
    port = rec.tap(ScriptedPort([b"\x31\x00", b"", b"\xff"]), "imu")
    port.write(b"\x10\x00\x31")
    assert port.read(2) == b"\x31\x00" and port.read() == b"" and port.read() == b"\xff"
    assert rec.close() == path
    assert path.exists() and not rec.active_path.exists()

    summary, messages, metadata = read_back(path)
    by_topic = {}
    for schema, channel, message, decoded in messages:
        by_topic.setdefault(channel.topic, []).append((schema, message, decoded))
        assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
        assert b"$ref" not in schema.data
        assert conforms(decoded, json.loads(schema.data)), (channel.topic, decoded)
        assert message.publish_time == message.log_time > 0
    for topic, message in MESSAGES.items():
        assert [d for _, _, d in by_topic[topic]] == [message]
    assert set(by_topic) == {*MESSAGES, "/events", "/serial/imu/tx", "/serial/imu/rx"}
    # one message per direction holds the chunks since the last write, each with its place
    # on the line (tx first here) and its time
    ((_, rx_msg, rx),) = by_topic["/serial/imu/rx"]
    assert base64.b64decode(rx["data"]) == b"\x31\x00\xff"
    assert rx["chunk_bytes"] == [2, 1] and rx["chunk_seq"] == [1, 2]
    assert rx["chunk_offset_ns"] == [0, 0] and rx_msg.log_time == rec.log_time_ns(6.0)
    ((_, _, tx),) = by_topic["/serial/imu/tx"]
    assert base64.b64decode(tx["data"]) == b"\x10\x00\x31" and tx["chunk_seq"] == [0]
    chunks = read_log(path).serial("imu")
    assert [c[3] for c in chunks] == [b"\x10\x00\x31", b"\x31\x00", b"\xff"]
    assert [c[1] for c in chunks] == ["tx", "rx", "rx"]

    # one schema per topic kind: the two drive states share theirs
    assert len(summary.schemas) == len({s.id for s, _, _, _ in messages}) == len(SCHEMAS) == 8
    assert {s.name for s, _, _, _ in messages} == set(SCHEMAS)

    (_, event_msg, event), *_ = by_topic["/events"]
    assert event["level"] == 4 and event["name"] == "twip-hil"  # Foxglove's node name
    assert event["message"] == "fault: tilt beyond the limit"
    assert event_category(event) == ("fault", "tilt beyond the limit")
    assert event["file"] == "test_recorder.py" and event["line"] > 0
    assert event["timestamp"]["sec"] * 10**9 + event["timestamp"]["nsec"] == event_msg.log_time

    run = metadata[RUN_METADATA]
    anchor_ns, anchor_s = int(run["anchor_wall_ns"]), float(run["anchor_clock_s"])
    assert anchor_s == 5.0 and run["clock"] == "sim"
    assert json.loads(run["config"]) == METADATA.config
    assert "twip-hil" in json.loads(run["versions"])
    _, imu_msg, _ = by_topic["/imu"][0]
    assert imu_msg.log_time == anchor_ns
    _, loop_msg, _ = by_topic["/loop"][0]
    assert loop_msg.log_time == anchor_ns + 6_000_000  # 6 ms after the anchor


def test_foreign_topic_is_refused_and_the_log_stays_usable(tmp_path):
    rec = Recorder(tmp_path / "x.mcap", SimClock(), RunMetadata())
    with pytest.raises(ValueError, match="not a twip-hil log topic"):
        rec.write("/camera", {"a": 1})
    with pytest.raises(ValueError):
        rec.tap(ScriptedPort([]), "bad role")
    rec.write("/loop", MESSAGES["/loop"])
    assert rec.close() == tmp_path / "x.mcap"
    assert read_log(tmp_path / "x.mcap").counts == {"/loop": 1}


def test_non_finite_floats_are_written_as_null(tmp_path):
    rec = Recorder(tmp_path / "x.mcap", SimClock(), RunMetadata())
    rec.write("/control", {**MESSAGES["/control"], "tau_asked_Nm": math.nan, "terms": {}})
    rec.write("/imu", {**MESSAGES["/imu"], "accel_mps2": [math.inf, 0.0, 1.0]})
    rec.close()
    _, messages, _ = read_back(tmp_path / "x.mcap")
    decoded = {c.topic: d for _, c, _, d in messages}
    assert decoded["/control"]["tau_asked_Nm"] is None
    assert decoded["/imu"]["accel_mps2"] == [None, 0.0, 1.0]


def test_the_tap_passes_everything_else_through(tmp_path):
    rec = Recorder(tmp_path / "x.mcap", SimClock(), RunMetadata())
    raw = ScriptedPort([b"abc", b"de"])
    with rec.tap(raw, "left") as port:
        assert port.in_waiting == 3 and port.fileno() == 42
        port.timeout = 0.25  # attribute writes reach the port
        assert raw.timeout == 0.25 and port.timeout == 0.25
        port.flush()
        assert raw.flushed
        port.reset_input_buffer()
        assert port.read(5) == b""  # nothing read: nothing logged
        port.write(b"O")
    assert raw.closed and raw.written == b"O"
    rec.close()
    assert read_log(tmp_path / "x.mcap").counts == {"/serial/left/tx": 1}


class _TakesPart:
    """A port whose writes return the counts given: fewer than written, or None."""

    def __init__(self, counts: list[int | None]) -> None:
        self.counts = counts

    def write(self, data) -> int | None:
        return self.counts.pop(0)


def test_a_tap_logs_what_each_write_took_as_it_was_then(tmp_path):
    rec = Recorder(tmp_path / "x.mcap", SimClock(), RunMetadata())
    port = rec.tap(_TakesPart([2, None, 3, 0, 0]), "left")
    buffer = bytearray(b"xyz")
    assert port.write(b"abcd") == 2  # the port took two
    assert port.write(buffer) is None  # all of it
    buffer[:] = b"XYZ"
    port.write(memoryview(b"efg"))
    port.write(b"")
    port.write(b"h")  # nothing taken
    rec.close()
    [(t_ns, _, data)] = read_log(tmp_path / "x.mcap").raw["/serial/left/tx"]
    chunks = decode_chunks(json.loads(data), t_ns)
    assert [(seq, chunk) for _, seq, chunk in chunks] == [(0, b"ab"), (1, b"xyz"), (2, b"efg")]


def _held_or_not(path: Path, hold: bool) -> list:
    """A cycle as the loop logs it, with ``hold`` and ``write_held`` or with ``write_all``
    at the same moments: chunks before and after the cycle's messages, then an event."""
    clock = SimClock()
    with Recorder(path, clock, RunMetadata()) as rec:
        port = rec.tap(ScriptedPort([b"O", b"O\x00", b"late"]), "left")
        port.write(b"\x10")
        port.read()
        cycle = [("/drive/left/state", MESSAGES["/drive/left/state"]), ("/loop", MESSAGES["/loop"])]
        if hold:
            rec.hold(cycle, 0.01)
        else:
            rec.write_all(cycle, 0.01)
        clock.sleep_until(0.015)
        port.write(b"\x01\x6c")  # the next cycle's, while the held batch waits
        if hold:
            rec.write_held()
        port.read()
        rec.hold([("/imu", MESSAGES["/imu"])], 0.02) if hold else rec.write_all(
            [("/imu", MESSAGES["/imu"])], 0.02
        )
        rec.event("warning", "serial_error/left", "bad CRC", 0.02)  # writes the held first
    with path.open("rb") as fh:  # in file order
        messages = list(make_reader(fh).iter_messages(log_time_order=False))
    start_ns = messages[0][2].log_time  # each recorder has its own wall-clock anchor
    return [
        (c.topic, m.log_time - start_ns, m.data if c.topic != "/events" else b"")
        for _, c, m in messages
    ]


def test_held_messages_land_where_write_all_would_have_put_them(tmp_path):
    held = _held_or_not(tmp_path / "held.mcap", True)
    assert held == _held_or_not(tmp_path / "now.mcap", False)
    assert [topic for topic, _, _ in held] == [
        "/serial/left/tx",
        "/serial/left/rx",
        "/drive/left/state",
        "/loop",
        "/serial/left/tx",
        "/serial/left/rx",
        "/imu",
        "/events",
    ]


def test_a_held_batch_is_written_by_the_close(tmp_path):
    rec = Recorder(tmp_path / "x.mcap", SimClock(), RunMetadata())
    rec.hold([("/control", MESSAGES["/control"])], 0.0)
    rec.close()
    assert read_log(tmp_path / "x.mcap").counts == {"/control": 1}


def test_an_unencodable_held_message_is_dropped_its_error_raised_the_log_finished(tmp_path):
    rec = Recorder(tmp_path / "x.mcap", SimClock(), RunMetadata())
    rec.write("/control", MESSAGES["/control"], 0.0)
    with pytest.raises(ValueError, match="foreign"):
        rec.hold([("/foreign", {})], 0.0)  # refused at once, as write_all refuses it
    rec.hold([("/loop", {**MESSAGES["/loop"], "cpu_us": object()})], 0.01)
    with pytest.raises(TypeError, match="cannot log a object"):
        rec.write_held()
    rec.write_held()  # raised once; the log goes on
    rec.write("/control", MESSAGES["/control"], 0.02)
    assert rec.close() == tmp_path / "x.mcap"
    assert read_log(tmp_path / "x.mcap").counts == {"/control": 2}


def test_unflushed_data_reaches_the_file_within_a_second_of_log_time(tmp_path):
    clock = SimClock()
    rec = Recorder(tmp_path / "x.mcap", clock, RunMetadata(rate_hz=100.0))
    for k in range(351):  # 3.5 s at 100 Hz, never closed
        clock.sleep_until(k * 0.01)
        rec.write("/loop", {**MESSAGES["/loop"], "cycle": k})
    salvaged = read_log(rec.active_path)
    assert not salvaged.report.finished
    assert 2.5 <= salvaged.span_s <= 3.5
    rec.close()
    assert read_log(tmp_path / "x.mcap").counts == {"/loop": 351}


def test_an_idle_log_is_flushed_by_wall_time(tmp_path):
    rec = Recorder(tmp_path / "x.mcap", RealClock(), RunMetadata(), flush_interval_s=0.1)
    rec.write("/loop", MESSAGES["/loop"])  # then nothing: only the idle flusher can write it
    deadline = time.monotonic() + 5.0
    counts = None
    while counts is None and time.monotonic() < deadline:
        time.sleep(0.05)
        with contextlib.suppress(LogError):
            counts = read_log(rec.active_path).counts
    assert counts == {"/loop": 1}
    rec.close()


def test_close_is_idempotent_and_safe_against_writing_threads(tmp_path):
    clock = RealClock()
    rec = Recorder(tmp_path / "x.mcap", clock, RunMetadata())
    written = [0, 0]
    stop = threading.Event()

    def writer(i: int) -> None:
        while not stop.is_set():
            rec.write(
                "/drive/left/state" if i else "/drive/right/state", MESSAGES["/drive/left/state"]
            )
            written[i] += 1

    threads = [threading.Thread(target=writer, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    time.sleep(0.2)
    closers = [threading.Thread(target=rec.close) for _ in range(3)]
    for t in closers:
        t.start()
    for t in closers:
        t.join()
    stop.set()
    for t in threads:
        t.join()
    assert rec.close() == tmp_path / "x.mcap" and rec.closed
    counts = read_log(tmp_path / "x.mcap").counts
    dropped = rec.dropped_after_close
    assert sum(counts.values()) + dropped == sum(written) and sum(counts.values()) > 0


def test_an_exception_in_the_block_still_finishes_the_log(tmp_path):
    path = tmp_path / "x.mcap"
    with pytest.raises(ZeroDivisionError), Recorder(path, SimClock(), RunMetadata()) as rec:
        rec.write("/loop", MESSAGES["/loop"])
        _ = 1 / 0
    assert path.exists() and not rec.active_path.exists()
    events = read_log(path).messages("/events")
    assert [event_category(m)[1] for _, m in events] == [
        "log closed on ZeroDivisionError: division by zero"
    ]


def test_an_unfinished_log_is_never_overwritten(tmp_path):
    rec = Recorder(tmp_path / "x.mcap", SimClock(), RunMetadata())
    with pytest.raises(LogPathError, match="recover"):
        Recorder(tmp_path / "x.mcap", SimClock(), RunMetadata())
    rec.close()


class SignalInsideAWrite:
    """A mirror that delivers ``signum`` to this process from inside the next write once
    armed: the recorder hands its mirror each write's messages under its lock."""

    def __init__(self) -> None:
        self.signum = None

    def __call__(self, batch) -> None:
        signum, self.signum = self.signum, None
        if signum is not None:
            os.kill(os.getpid(), signum)
            time.sleep(0.01)  # the handler runs here, inside the write


def test_a_signal_inside_a_write_finishes_the_log_once_the_write_is_done(tmp_path):
    path = tmp_path / "x.mcap"
    inside = SignalInsideAWrite()
    rec = Recorder(path, SimClock(), RunMetadata(), mirror=inside)
    with rec.finish_on_signals():
        rec.write("/loop", MESSAGES["/loop"])
        inside.signum = signal.SIGTERM
        with pytest.raises(SystemExit) as exit_info:
            rec.write("/control", MESSAGES["/control"])
    assert exit_info.value.code == 128 + signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    log = read_log(path)
    assert log.counts == {"/loop": 1, "/control": 1, "/events": 1}
    assert event_category(log.messages("/events")[0][1])[1] == "log finished on SIGTERM"


def test_close_from_an_owner_signal_handler_inside_a_write(tmp_path):
    path = tmp_path / "x.mcap"
    inside = SignalInsideAWrite()
    rec = Recorder(path, SimClock(), RunMetadata(), mirror=inside)
    previous = signal.signal(signal.SIGUSR1, lambda signum, frame: rec.close())
    try:
        inside.signum = signal.SIGUSR1
        rec.write("/loop", MESSAGES["/loop"])
    finally:
        signal.signal(signal.SIGUSR1, previous)
    assert rec.closed and path.exists()
    assert read_log(path).counts == {"/loop": 1}


WRITER_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from twip_hil.clock import RealClock
    from twip_hil.record.metadata import RunMetadata
    from twip_hil.record.recorder import Recorder
    rec = Recorder(sys.argv[1], RealClock(), RunMetadata(rate_hz=100.0))
    try:
        with rec.finish_on_signals():
            k = 0
            while True:
                rec.write("/loop", {"cycle": k, "period_us": 1e4, "compute_us": 1.0,
                                    "io_us": 1.0, "overrun": False, "missed": 0})
                if k == 5:
                    print("ready", flush=True)
                k += 1
                time.sleep(0.01)
    except KeyboardInterrupt:
        sys.exit(130)
    """
)


@pytest.mark.parametrize(
    ("signum", "code"),
    [(signal.SIGINT, 130), (signal.SIGTERM, 128 + 15), (signal.SIGHUP, 128 + 1)],
)
def test_sigint_sigterm_sighup_finish_the_log(tmp_path, signum, code):
    path = tmp_path / "x.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER_SCRIPT, str(path)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "ready"
    proc.send_signal(signum)
    assert proc.wait(timeout=20) == code
    log = read_log(path)
    assert log.report.finished and log.notice() is None
    assert log.counts["/loop"] >= 6
    assert (
        event_category(log.messages("/events")[-1][1])[1]
        == f"log finished on {signal.Signals(signum).name}"
    )


def _mcap_js(cache: Path) -> Path:
    """node_modules with @mcap/core and a zstd decoder, installed once per cache."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node/npm not installed: the TypeScript MCAP reader cannot run")
    if not (cache / "node_modules" / "@mcap" / "core").exists():
        try:
            subprocess.run(
                ["npm", "install", "--prefix", str(cache), "--no-audit", "--no-fund",
                 "--silent", "@mcap/core@2", "fzstd@0.1"],
                check=True, capture_output=True, timeout=180,
            )  # fmt: skip
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as error:
            pytest.skip(f"npm could not install @mcap/core (offline?): {error}")
    return cache


def _read_with_typescript(js_dir: Path, path: Path, *extra: str) -> dict:
    out = subprocess.run(
        ["node", str(TESTS / "read_mcap.mjs"), str(path), *extra],
        env={**os.environ, "MCAP_JS_DIR": str(js_dir)},
        check=True, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    return json.loads(out.stdout)


def test_the_typescript_reference_reader_reads_the_log(tmp_path, tmp_path_factory, request):
    cache = getattr(request.config, "cache", None)
    js_dir = _mcap_js(cache.mkdir("mcap-js") if cache else tmp_path_factory.mktemp("mcap-js"))
    clock = SimClock()
    rec = Recorder(tmp_path / "x.mcap", clock, METADATA, chunk_size_bytes=4096)
    for k in range(300):
        clock.sleep_until(k * 0.01)
        for topic, message in MESSAGES.items():
            rec.write(topic, message)
        rec.tap(ScriptedPort([bytes(range(k % 40))]), "imu").read()
    rec.event("info", "state", "done")
    rec.close()
    ours = read_log(tmp_path / "x.mcap")

    theirs = _read_with_typescript(js_dir, tmp_path / "x.mcap")
    assert theirs["counts"] == ours.counts
    assert theirs["statistics_count"] == sum(ours.counts.values())
    assert theirs["library"].startswith("twip-hil/")
    assert theirs["metadata"][RUN_METADATA]["controller"] == "hinf"
    for topic, message in MESSAGES.items():
        first = theirs["first"][topic]
        assert int(first.pop("__log_time")) == int(first.pop("__publish_time")) > 0
        assert first == message
        assert theirs["schemas"][topic]["encoding"] == "jsonschema"

    # an unfinished log: the streaming reader takes every complete chunk before the cut
    cut = tmp_path / "cut.mcap.active"
    cut.write_bytes((tmp_path / "x.mcap").read_bytes()[: ours.report.size_bytes // 2])
    salvaged = read_log(cut)
    streamed = _read_with_typescript(js_dir, cut, "--stream")
    assert streamed["counts"] == salvaged.counts and not streamed["done"]


FULL_DISK_WRITER = textwrap.dedent(
    """
    import resource, signal, sys
    from twip_hil.clock import SimClock
    from twip_hil.record.metadata import RunMetadata
    from twip_hil.record.recorder import LogWriteError, Recorder
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))
    clock = SimClock()
    rec = Recorder(sys.argv[1], clock, RunMetadata(rate_hz=100.0))
    try:
        for k in range(100_000):
            clock.sleep_until(k * 0.01)
            rec.write("/loop", {"cycle": k, "period_us": 1e4, "compute_us": 1.0 * k,
                                "io_us": 1.0, "overrun": False, "missed": 0})
    except LogWriteError as error:
        print("raised", k, error)
    rec.write("/events", {"message": "after"})  # dropped, counted, never raises
    print("closed", rec.close())
    print("failure", rec.failure)
    """
)


def test_a_full_disk_keeps_what_was_flushed_and_says_what_was_lost(tmp_path):
    path = tmp_path / "full.mcap"
    out = subprocess.run(
        [sys.executable, "-c", FULL_DISK_WRITER, str(path)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0 and out.stderr == "", out.stderr
    raised, closed, failure = out.stdout.splitlines()
    written = int(raised.split()[1])
    assert "File too large" in raised and "keeps at least the run up to t = " in raised
    assert closed == f"closed {path}.active" and not path.exists()
    kept_s = float(failure.split("t = ")[1].split()[0])
    lost = int(failure.split("at most ")[1].split()[0])
    log = read_log(Path(f"{path}.active"))
    # every message is in the file or counted as lost: the failed write, the one after too
    assert log.counts["/loop"] <= written + 1 <= log.counts["/loop"] + lost - 1
    assert kept_s <= log.span_s <= kept_s + 1.01


def test_a_log_directory_removed_mid_run_is_a_failure_not_a_traceback(tmp_path):
    directory = tmp_path / "logs"
    directory.mkdir()
    rec = Recorder(directory / "x.mcap", SimClock(), RunMetadata())
    rec.write("/loop", MESSAGES["/loop"])
    shutil.rmtree(directory)
    rec.close()
    assert "could not be finished" in rec.failure and "removed" in rec.failure


@pytest.mark.parametrize(
    ("make", "needle"),
    [
        (lambda d: (d / "file").write_text("x") and d / "file" / "x.mcap", "is not a directory"),
        (lambda d: (d / "f").write_text("x") and d / "f" / "sub" / "x.mcap", "Not a directory"),
        (lambda d: Path("/proc/x.mcap"), "cannot create the log /proc/x.mcap.active"),
        (lambda d: (d / "x.mcap").write_text("x") and d / "x.mcap", "exists: give another"),
    ],
)
def test_a_log_that_cannot_be_created_is_one_line(tmp_path, make, needle):
    with pytest.raises(LogPathError, match=needle):
        Recorder(make(tmp_path), SimClock(), RunMetadata())


def test_default_log_names_never_collide(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    recorders = [Recorder(None, SimClock(), RunMetadata()) for _ in range(3)]
    paths = [rec.close() for rec in recorders]
    assert len(set(paths)) == 3 and all(p.exists() and p.parent.name == "logs" for p in paths)
