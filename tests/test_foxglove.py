"""What Foxglove makes of the logs and of the live view, checked with Foxglove's own code.

- Its JSON-schema parser (the function its app uses to turn a jsonschema into fields), run
  from the published Foxglove Studio bundle over every schema a real run's log holds.
- Its WebSocket client (@foxglove/ws-protocol) against the live view of a recorder, of
  `run --live` and of `replay --live`.

Both are installed with npm at test time (once per pytest cache) and skipped, with the reason,
where npm cannot install them.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import pytest
from doubles import ScriptedPort

from twip_hil.clock import SimClock
from twip_hil.record.live import LiveView
from twip_hil.record.logread import read_log
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.recorder import Recorder
from twip_hil.record.schemas import SCHEMAS, schema_for_topic

pytestmark = pytest.mark.timeout(120)
TESTS = Path(__file__).parent
STUDIO = "@foxglove/studio-base@1.48.0"
JSON_TYPES = {
    "number": (int, float),
    "integer": (int,),
    "string": (str,),
    "boolean": (bool,),
    "object": (dict,),
    "array": (list,),
}


def _cache(request, tmp_path_factory, name: str) -> Path:
    cache = getattr(request.config, "cache", None)
    return cache.mkdir(name) if cache else tmp_path_factory.mktemp(name)


def _npm(*args: str) -> None:
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node/npm not installed: Foxglove's TypeScript code cannot run")
    try:
        subprocess.run(["npm", *args], check=True, capture_output=True, timeout=300)
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as error:
        pytest.skip(f"npm could not fetch Foxglove's packages (offline?): {error}")


@pytest.fixture
def ws_js(request, tmp_path_factory) -> Path:
    """node_modules with @foxglove/ws-protocol and ws."""
    cache = _cache(request, tmp_path_factory, "foxglove-ws")
    if not (cache / "node_modules" / "@foxglove" / "ws-protocol").exists():
        _npm("install", "--prefix", str(cache), "--no-audit", "--no-fund", "--silent",
             "@foxglove/ws-protocol@0.8", "ws@8")  # fmt: skip
    return cache


@pytest.fixture
def studio_bundle(request, tmp_path_factory) -> Path:
    """The Foxglove Studio bundle that holds its parseJsonSchema (one file of the package)."""
    cache = _cache(request, tmp_path_factory, "foxglove-studio")
    index = cache / "package" / "assets" / "index.js"
    if not index.exists():
        _npm("pack", STUDIO, "--silent", "--pack-destination", str(cache))
        (tarball,) = cache.glob("*.tgz")
        with tarfile.open(tarball) as tar:
            tar.extract("package/assets/index.js", cache, filter="data")
        tarball.unlink()
    return index


def conforms(message: dict, schema: dict) -> list[str]:
    """What in ``message`` its schema does not allow (types, required, unknown fields)."""
    problems = [f"missing {k}" for k in schema.get("required", []) if k not in message]
    for key, value in message.items():
        field = schema["properties"].get(key)
        if field is None:
            problems.append(f"unknown field {key}")
        elif "type" in field and not isinstance(value, JSON_TYPES[field["type"]]):
            problems.append(f"{key}={value!r} is not {field['type']}")
        elif field.get("type") == "object" and "properties" in field:
            problems += [f"{key}.{p}" for p in conforms(value, field)]
    return problems


@pytest.fixture(scope="module")
def run_log(tmp_path_factory) -> Path:
    """A short closed-loop run against the emulated robot, on the simulated clock."""
    path = tmp_path_factory.mktemp("run") / "run.mcap"
    subprocess.run(
        [sys.executable, "-m", "twip_hil", "run", "--clock", "sim", "--duration", "0.5",
         "--log", str(path)],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    return path


def test_foxglove_parses_every_schema_a_run_writes(run_log, studio_bundle):
    from mcap.reader import make_reader

    first: dict[str, tuple] = {}
    with run_log.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            decoded = json.loads(message.data)
            assert conforms(decoded, json.loads(schema.data)) == [], (channel.topic, decoded)
            first.setdefault(schema.name, (json.loads(schema.data), decoded))
    assert set(first) == set(SCHEMAS)  # a real run writes every kind of message
    payload = [{"name": n, "schema": s, "message": m} for n, (s, m) in first.items()]
    # Two schemas the parser must refuse: it is strict, so the test can fail.
    payload += [
        {"name": "nullable", "schema": {"type": "object", "properties": {
            "v": {"type": ["integer", "null"]}}}},
        {"name": "no properties", "schema": {"type": "object", "properties": {
            "terms": {"type": "object", "additionalProperties": {"type": "number"}}}}},
    ]  # fmt: skip
    out = subprocess.run(
        ["node", str(TESTS / "foxglove_schemas.mjs")],
        input=json.dumps(payload), env={**os.environ, "STUDIO_INDEX_JS": str(studio_bundle)},
        check=True, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    parsed = json.loads(out.stdout)
    assert not parsed.pop("nullable")["ok"] and not parsed.pop("no properties")["ok"]
    assert {name: r.get("error") for name, r in parsed.items() if not r["ok"]} == {}
    fields = {n: r["datatypes"] for n, r in parsed.items()}
    assert fields["twip_hil.DriveState"]["twip_hil.DriveState"] == [
        "velocity_rpm:float64", "current_mA:float64", "statusword:float64",
    ]  # fmt: skip
    assert "KDsu:float64" in fields["twip_hil.Control"]["twip_hil.Control.terms"]
    assert "k_theta:float64" in fields["twip_hil.Control"]["twip_hil.Control.terms"]
    assert "level:uint32" in fields["foxglove.Log"]["foxglove.Log"]
    assert fields["twip_hil.SerialChunk"]["twip_hil.SerialChunk"] == [
        "data:uint8[]", "chunk_bytes:float64[]", "chunk_offset_ns:float64[]", "chunk_seq:float64[]",
    ]  # fmt: skip
    chunk = parsed["twip_hil.SerialChunk"]["message"]["data"]
    import base64

    assert bytes(chunk) == base64.b64decode(first["twip_hil.SerialChunk"][1]["data"])


def _client(ws_js: Path, url: str, count: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        ["node", str(TESTS / "foxglove_client.mjs"), url, str(count), *extra],
        env={**os.environ, "FOXGLOVE_JS_DIR": str(ws_js)},
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _wait_for(proc: subprocess.Popen, needle: str) -> None:
    for line in proc.stderr:
        if needle in line:
            return
    raise AssertionError(f"client ended before {needle!r}")


def _control(k: int) -> dict:
    return {
        "theta_rad": k * 1e-3, "theta_dot_rad_s": 0.5, "phi_dot_rad_s": -1.0,
        "phi_dot_ref_rad_s": 0.0, "tau_asked_Nm": 9.0, "tau_sent_Nm": 8.0,
        "controller": "hinf", "terms": {"KDsu": 1.5},
    }  # fmt: skip


def _check_channels(out: dict, topics: set[str]) -> None:
    assert out["server"] == "twip-hil" and out["subprotocol"] == "foxglove.sdk.v1"
    advertised = {c["topic"]: c for c in out["channels"]}
    assert topics <= set(advertised)
    for topic in topics:
        c, kind = advertised[topic], schema_for_topic(topic)
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == ("json", kind, "jsonschema")
        assert json.loads(c["schema"]) == SCHEMAS[kind]  # the log's schema, as the log has it


def test_a_foxglove_client_sees_the_channels_and_decodes_control(tmp_path, ws_js):
    view = LiveView("127.0.0.1", 0)
    clock = SimClock()
    rec = Recorder(tmp_path / "x.mcap", clock, RunMetadata(controller="hinf"), mirror=view.publish)
    view.advertise(["/control", "/loop", "/serial/imu/rx"])  # as run --live does
    try:
        rec.write("/drive/left/state", {"velocity_rpm": 10})
        rec.event("info", "state", "started")
        client = _client(ws_js, view.url, 20)
        _wait_for(client, "advertised")
        k = 0
        while client.poll() is None and k < 5000:
            clock.sleep_until(k * 0.01)
            rec.write("/control", _control(k))
            rec.write("/loop", {"cycle": k, "period_us": 1e4, "compute_us": 1.0, "io_us": 2.0,
                                "overrun": False, "missed": 0})  # fmt: skip
            rec.tap(ScriptedPort(repeat=bytes([k % 256])), "imu").read()
            k += 1
            time.sleep(0.002)
        out = json.loads(client.communicate(timeout=30)[0])
    finally:
        rec.close()
        view.close()
    got = {t: sum(m["topic"] == t for m in out["messages"]) for t in {"/control", "/loop"}}
    advertised = sorted(c["topic"] for c in out["channels"])
    assert out["done"], (
        f"the client did not get 20 /control messages: {got}, {advertised}, {out['status']}"
    )
    _check_channels(out, {"/drive/left/state", "/events", "/control", "/loop"})
    controls = [m for m in out["messages"] if m["topic"] == "/control"]
    for m in controls:
        assert conforms(m["message"], SCHEMAS["twip_hil.Control"]) == []
        k = round(m["message"]["theta_rad"] * 1e3)
        assert m["message"] == _control(k)
        assert int(m["log_time"]) == rec.log_time_ns(k * 0.01)  # the log's time
    assert view.errors == 0


def test_a_hung_or_vanished_viewer_does_not_hold_up_the_recorder(tmp_path, ws_js):
    """A viewer that stops reading, and one that goes away: every write still returns (a
    hang here would stop the test at its timeout), and a viewer that reads still gets data."""
    view = LiveView("127.0.0.1", 0)
    rec = Recorder(tmp_path / "x.mcap", SimClock(), RunMetadata(), mirror=view.publish)
    try:
        rec.write("/control", _control(0))
        hung = _client(ws_js, view.url, 1, "stall")
        _wait_for(hung, "stalled")
        gone = _client(ws_js, view.url, 10**6)
        _wait_for(gone, "advertised")
        for k in range(20000):  # megabytes: more than any socket buffer holds
            rec.write("/control", _control(k))
            if k == 5000:
                gone.kill()
        reader = _client(ws_js, view.url, 5)
        _wait_for(reader, "advertised")
        k = 20000
        while reader.poll() is None and k < 30000:
            rec.write("/control", _control(k))
            k += 1
            time.sleep(0.002)
        out = json.loads(reader.communicate(timeout=30)[0])
        assert out["done"]
    finally:
        for proc in (hung, gone):
            proc.kill()
            proc.wait()
        rec.close()
        view.close()
    assert view.errors == 0
    assert read_log(tmp_path / "x.mcap").counts["/control"] == k + 1  # all logged


def _served_url(proc: subprocess.Popen) -> str:
    for line in proc.stderr:
        if "ws://" in line:
            return line[line.index("ws://") :].split()[0]
    raise AssertionError("no live view announced on stderr")


def test_run_live_serves_the_run(tmp_path, ws_js):
    log = tmp_path / "run.mcap"
    proc = subprocess.Popen(
        # the simulated clock: the run cannot fault on a loaded machine's stalls
        [sys.executable, "-m", "twip_hil", "run", "--clock", "sim", "--duration", "6",
         "--live", "127.0.0.1:0", "--log", str(log), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        client = _client(ws_js, _served_url(proc), 20)
        out = json.loads(client.communicate(timeout=30)[0])
        assert proc.wait(timeout=60) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=20)
    assert out["done"]
    _check_channels(out, {"/control", "/imu", "/loop", "/drive/left/state", "/plant/truth"})
    assert {c["topic"] for c in out["channels"]} == {
        t for t in read_log(log).counts if not t.startswith("/serial/")
    } | {f"/serial/{role}/{way}" for role in ("imu", "left", "right") for way in ("rx", "tx")}
    logged = {log_ns: m for log_ns, _, m in _raw(log, "/control")}
    for m in out["messages"]:
        if m["topic"] == "/control":
            assert m["message"] == logged[int(m["log_time"])]  # the message as logged


def _raw(path: Path, topic: str) -> list[tuple[int, int, dict]]:
    return [(ns, n, json.loads(data)) for ns, n, data in read_log(path).raw[topic]]


def test_replay_live_plays_the_log(run_log, ws_js):
    # A live replay waits for no viewer: at a twentieth of the recorded pace its 50 cycles
    # take 10 s, time for the client (node's start, on a loaded machine seconds) to subscribe
    # while 10 /control messages are still to come.
    proc = subprocess.Popen(
        [sys.executable, "-m", "twip_hil", "replay", str(run_log), "--live", "127.0.0.1:0",
         "--speed", "0.05", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        client = _client(ws_js, _served_url(proc), 10)
        out = json.loads(client.communicate(timeout=30)[0])
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert json.loads(stdout)["cycles"] == 50  # then the summary, as without --live
    assert out["done"]
    _check_channels(out, {"/control", "/loop"})
    logged = {ns: m for ns, _, m in _raw(run_log, "/control")}
    controls = [m for m in out["messages"] if m["topic"] == "/control"]
    assert all(m["message"] == logged[int(m["log_time"])] for m in controls)
    times = [int(m["log_time"]) for m in controls]
    assert times == sorted(times)


def test_live_bad_address_is_one_line_and_exit_2(tmp_path):
    for args in (["run", "--live", "nope"], ["replay", "x.mcap", "--live", "1:2:3:99999"]):
        out = subprocess.run(
            [sys.executable, "-m", "twip_hil", *args, "--log", str(tmp_path / "x.mcap")]
            if args[0] == "run"
            else [sys.executable, "-m", "twip_hil", *args],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        assert out.returncode == 2 and out.stderr.count("\n") == 1 and "--live" in out.stderr
