"""The run metadata record (``twip-hil.run``): one writer, one reader, and a log that lacks a
field the reader needs is refused with the field's name, never given a default."""

import subprocess
import sys

import pytest

from twip_hil.clock import SimClock
from twip_hil.record.logread import LogError, read_log
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.recorder import Recorder
from twip_hil.record.replay import counterfactual
from twip_hil.record.verify import verify

# What ``twip-hil run`` against the emulated robot wrote before the record was typed (the
# anchors and versions aside): the keys in their order, each value's format.
RUN_RECORD = {
    "controller": "hinf",
    "controller_options": '{"w1s": 0.4, "w1r": 2.0, "w2r": 15.0, "wus": 0.4, "wur": 0.35, '
    '"gamma": 5.0}',
    "controller_source": '{"spec": "hinf", "target": "twip_hil.control.controller:hinf", '
    '"version": "0.1.0"}',
    "command_line": "twip-hil run --clock sim --duration 0.2",
    "config": '{"loop": {"rate_hz": 100.0}, "drives": {"baud": 115200, "left_node": 1}}',
    "params": '{"m": 3.75, "l": 0.1435}',
    "weights": '{"w1s": 0.4, "gamma": 5.0}',
    "rate_hz": "100.0",
    "emulated": "true",
    "dry_run": "false",
    "emulated_robot": '{"theta0_deg": 5.0, "gateway": false, "faults": [], "seed": null}',
    "ports": '{"imu": "/dev/pts/3", "left": "/dev/pts/5", "right": "/dev/pts/7"}',
    "clock": "sim",
    "versions": '{"twip-hil": "0.1.0", "python": "3.11.2"}',
    "anchor_wall_ns": "1754300000123456789",
    "anchor_clock_s": "0.0",
}
CLI = [sys.executable, "-m", "twip_hil"]


def test_the_record_reads_typed_and_writes_back_byte_for_byte():
    run = RunMetadata.from_record(RUN_RECORD, "x.mcap")
    assert run.rate_hz == 100.0 and run.dry_run is False and run.emulated is True
    assert run.config["drives"]["baud"] == 115200 and run.anchor_wall_ns == 1754300000123456789
    assert run.controller_source["spec"] == "hinf"
    assert run.to_record() == RUN_RECORD
    assert list(run.to_record()) == list(RUN_RECORD)


def test_a_key_it_does_not_know_is_kept_as_the_file_has_it():
    run = RunMetadata.from_record({"rate_hz": "50.0", "operator": "ada"})
    assert run.extra == {"operator": "ada"} and run.as_dict() == {
        "rate_hz": 50.0,
        "operator": "ada",
    }
    assert run.to_record() == {"rate_hz": "50.0", "operator": "ada"}


def test_the_recorder_adds_the_clock_the_versions_and_the_anchors(tmp_path):
    with Recorder(tmp_path / "x.mcap", SimClock(start_s=2.5), RunMetadata(rate_hz=100.0)):
        pass
    run = read_log_or_metadata(tmp_path / "x.mcap")
    assert run.clock == "sim" and run.anchor_clock_s == 2.5 and run.rate_hz == 100.0
    assert "twip-hil" in run.versions and run.anchor_wall_ns > 0


def read_log_or_metadata(path):
    """The run metadata of a log that may hold no message (read_log refuses those)."""
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        record = next(m for m in make_reader(fh).iter_metadata() if m.name == "twip-hil.run")
    return RunMetadata.from_record(record.metadata, path.name)


@pytest.mark.parametrize(
    ("key", "text", "says"),
    [
        ("rate_hz", "fast", "rate_hz is unusable"),
        ("rate_hz", "0.0", "rate_hz is unusable: '0.0' is not a positive rate"),
        ("rate_hz", "nan", "rate_hz is unusable"),
        ("config", "[1, 2]", "config is unusable: a list, not a dict"),
        ("dry_run", '"no"', "dry_run is unusable: a str, not a bool"),
        ("params", "{", "params is unusable"),
        ("anchor_wall_ns", "1.5", "anchor_wall_ns is unusable"),
    ],
)
def test_a_value_that_does_not_parse_is_named(key, text, says):
    with pytest.raises(LogError, match=rf"^x.mcap: the run metadata's {says}"):
        RunMetadata.from_record({**RUN_RECORD, key: text}, "x.mcap")


def test_a_missing_field_is_named_where_it_is_needed():
    run = RunMetadata.from_record({"clock": "sim"}, "x.mcap")
    assert run.rate_hz is None  # the summary's target rate is null then, as documented
    with pytest.raises(LogError, match=r"^x.mcap: the run metadata has no rate_hz$"):
        run.need("rate_hz")
    with pytest.raises(LogError, match=r"has no config.drives.frame_timeout_ms$"):
        run.need_config("drives", "frame_timeout_ms", (int, float))
    with pytest.raises(LogError, match=r"has no params$"):
        run.twip_params()
    configured = RunMetadata(config={"drives": {"left_node": "one"}}, source="x.mcap")
    with pytest.raises(LogError, match=r"config.drives.left_node is unusable: 'one'"):
        configured.need_config("drives", "left_node", int)


def _control_log(path, metadata: RunMetadata) -> None:
    clock = SimClock()
    with Recorder(path, clock, metadata) as rec:
        for k in range(3):
            clock.sleep_until(0.01 * k)
            rec.write(
                "/control",
                {"theta_rad": 0.1, "theta_dot_rad_s": 0.0, "phi_dot_rad_s": 0.0,
                 "phi_dot_ref_rad_s": 0.0, "tau_asked_Nm": 1.0, "tau_sent_Nm": 1.0,
                 "controller": "hinf", "terms": {}},
            )  # fmt: skip


def test_verify_and_the_counterfactual_name_the_field_a_log_lacks(tmp_path):
    """Once, a log without weights was verified with the paper's, and one without a rate
    re-ran its controller at 100 Hz: now each says what it lacks."""
    path = tmp_path / "bare.mcap"
    _control_log(path, RunMetadata(controller="hinf", rate_hz=100.0))
    log = read_log(path)
    with pytest.raises(LogError, match=r"bare.mcap: the run metadata has no params"):
        verify(log)
    with pytest.raises(LogError, match=r"bare.mcap: the run metadata has no params"):
        counterfactual(log, None, {})
    path = tmp_path / "no-weights.mcap"
    _control_log(path, RunMetadata(controller="hinf", rate_hz=100.0, params={}))
    with pytest.raises(LogError, match=r"no-weights.mcap: the run metadata has no weights"):
        verify(read_log(path))
    path = tmp_path / "no-rate.mcap"
    _control_log(path, RunMetadata(controller="lqr", params={}))
    with pytest.raises(LogError, match=r"no-rate.mcap: the run metadata has no rate_hz"):
        counterfactual(read_log(path), None, {})


def test_replay_verify_refuses_a_log_without_what_it_needs_in_one_line(tmp_path):
    path = tmp_path / "bare.mcap"
    _control_log(path, RunMetadata(controller="hinf", rate_hz=100.0))
    out = subprocess.run(
        [*CLI, "replay", "--verify", str(path)], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 2
    assert out.stderr == "twip-hil replay: bare.mcap: the run metadata has no params\n"
