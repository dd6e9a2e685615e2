"""The summary's timing figures from the log alone: achieved vs target rate, the host's turn
latency from the raw serial times, and the warning with its likeliest cause."""

from __future__ import annotations

import json

import pytest
from doubles import ScriptedPort

from twip_hil.clock import SimClock
from twip_hil.record.messages import loop_message
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.recorder import Recorder
from twip_hil.record.summary import report, report_and_warning, summarize


def _loop(cycle: int, *, io_us: float, overrun: bool, late_us: float = 0.0) -> dict:
    return loop_message(
        cycle=cycle,
        period_us=20000.0,
        compute_us=20.0,
        io_us=io_us,
        overrun=overrun,
        missed=1 if overrun else 0,
        wake_late_us=late_us,
        cpu_us=150.0,
        gc_in_cycle=0,
    )


def _record(
    path,
    cycles: int,
    *,
    clock_name: str,
    io_us: float,
    every_s: float,
    baud: int | None = None,
    pipeline: bool = False,
) -> None:
    clock = SimClock()
    config = None if baud is None else {"drives": {"baud": baud, "pipeline": pipeline}}
    metadata = RunMetadata(rate_hz=100.0, clock=clock_name, config=config)
    with Recorder(path, clock, metadata) as rec:
        port = rec.tap(ScriptedPort(repeat=b"O"), "left")  # every read: one byte
        for k in range(cycles):
            t = k * every_s
            clock.sleep_until(t)
            port.write(b"\x10")  # a request: no turn, nothing was awaited
            clock.sleep_until(t + 0.001)
            port.read()
            clock.sleep_until(t + 0.001 + 40e-6)  # the host answers 40 us after the read
            port.write(b"\x02")
            clock.sleep_until(t + 0.002)
            port.read()
            clock.sleep_until(t + 0.002 + 250e-6 * (k == 0))  # one slow turn
            port.write(b"O")
            rec.write("/loop", _loop(k, io_us=io_us, overrun=every_s > 0.01), t)


def test_a_run_at_half_its_rate_says_so_and_blames_the_io(tmp_path):
    _record(tmp_path / "slow.mcap", 50, clock_name="real", io_us=19000.0, every_s=0.02)
    summary = summarize(tmp_path / "slow.mcap")
    assert summary["target_rate_hz"] == 100.0
    assert summary["rate_hz"] == pytest.approx(50 / (49 * 0.02 + 0.01))
    warning = summary["rate_warning"]
    assert "achieved" in warning and "50 of 50 cycles overran" in warning
    assert "serial I/O takes 19.00 ms of the 10.00 ms period" in warning
    turns = summary["host_turn_latency_us"]
    assert turns["p50"] == pytest.approx(40.0, abs=0.01)
    assert turns["max"] == pytest.approx(250.0, abs=0.01)
    text = report(tmp_path / "slow.mcap", as_json=False)  # what replay prints
    assert "Hz achieved of 100 Hz asked" in text and "host turn    p50 40.0" in text
    assert f"warning      {warning}" in text


@pytest.mark.parametrize(
    ("baud", "cause"),
    [
        (
            115200,
            "only 0.43 ms of it the busiest drive line's bytes on the wire at 115200 baud "
            "(the devices answer slowly",
        ),
        (
            2400,
            "20.83 ms of it the busiest drive line's bytes on the wire at 2400 baud "
            "(too low a baud for this rate)",
        ),
    ],
)
def test_slow_io_is_put_down_to_the_wire_or_to_the_turns_by_the_bytes_at_the_baud(
    tmp_path, baud, cause
):
    """Five bytes a cycle on the line: 0.43 ms of wire at 115200 of the 19 ms the I/O took,
    20.8 ms at 2400."""
    path = tmp_path / f"slow-{baud}.mcap"
    _record(path, 50, clock_name="real", io_us=19000.0, every_s=0.02, baud=baud)
    warning = summarize(path)["rate_warning"]
    assert "serial I/O takes 19.00 ms of the 10.00 ms period, " + cause in warning


@pytest.mark.parametrize("pipeline", [False, True])
def test_slow_io_names_the_rate_the_line_holds_and_pipelining(tmp_path, pipeline):
    """19 ms of I/O a cycle fills 60 % of a 32 ms period: 32 Hz."""
    path = tmp_path / f"slow-{pipeline}.mcap"
    _record(path, 50, clock_name="real", io_us=19000.0, every_s=0.02, baud=2400, pipeline=pipeline)
    warning = summarize(path)["rate_warning"]
    assert "(too low a baud for this rate); the line holds about 32 Hz" in warning
    assert ("[drives] pipeline = true" in warning) is not pipeline


def test_an_on_time_run_has_no_warning_and_a_simulated_clock_no_turn_latency(tmp_path):
    _record(tmp_path / "ok.mcap", 50, clock_name="sim", io_us=3000.0, every_s=0.01)
    summary = summarize(tmp_path / "ok.mcap")
    assert summary["rate_hz"] == pytest.approx(100.0) and summary["rate_warning"] is None
    assert summary["host_turn_latency_us"] == {"p50": None, "p99": None, "max": None}


def test_outlier_overruns_are_put_down_to_what_set_each_episode_off(tmp_path):
    """A run whose usual cycle fits: the overruns come from stalls, not from the rate."""
    path = tmp_path / "stalls.mcap"
    clock = SimClock()
    stalls = {10: {"io_us": 15000.0}, 11: {"late_us": 5000.0}, 50: {"late_us": 3000.0}}
    with Recorder(path, clock, RunMetadata(rate_hz=100.0, clock="real")) as rec:
        for k in range(100):
            clock.sleep_until(k * 0.01)
            stall = stalls.get(k, {})
            message = _loop(
                k,
                io_us=stall.get("io_us", 3000.0),
                overrun=bool(stall),
                late_us=stall.get("late_us", 0.0),
            )
            rec.write("/loop", message, k * 0.01)
    warning = summarize(path)["rate_warning"]
    assert warning.startswith("3 of 100 cycles overran (3.0 %): the usual cycle fits")
    assert "serial I/O p50 3.00 ms of the 10.00 ms period" in warning
    assert "2 episode(s)" in warning
    assert "1 began with serial I/O of up to 15.0 ms" in warning
    assert "1 with a cycle that woke up to 3.0 ms late" in warning
    assert "serial I/O takes" not in warning  # the rate is not to blame


def test_a_run_of_a_few_cycles_names_no_cause(tmp_path):
    """A line failure ended the run in its second cycle, the first slow with retries."""
    path = tmp_path / "short.mcap"
    clock = SimClock()
    with Recorder(path, clock, RunMetadata(rate_hz=100.0, clock="real")) as rec:
        for k, io_us in enumerate((18590.0, 5200.0)):
            clock.sleep_until(k * 0.01)
            rec.write("/loop", _loop(k, io_us=io_us, overrun=k == 0), k * 0.01)
    warning = summarize(path)["rate_warning"]
    assert warning == "1 of 2 cycles overran (50.0 %): too few cycles (2) to tell why"
    # On stderr it would only stand beside the failure that says why; the summary keeps it.
    text, beside_failure = report_and_warning(path, as_json=True, failed=True)
    assert beside_failure is None and json.loads(text)["rate_warning"] == warning
    assert report_and_warning(path, as_json=True)[1] == warning  # a short run that ended well


@pytest.mark.parametrize(("compute_us", "named"), [(6000.0, True), (4000.0, False)])
def test_a_controller_taking_half_the_period_is_named(tmp_path, compute_us, named):
    """The rate holds and nothing overruns: still, a usual step of half the period or more
    is the controller's to fix, and the warning names it."""
    from twip_hil.record.summary import rate_warning

    loop = [
        (k * 0.01, {**_loop(k, io_us=1000.0, overrun=False), "compute_us": compute_us})
        for k in range(50)
    ]
    warning = rate_warning(loop, 100.0, 100.0, 0, controller="lab/pd.py:PD")
    if named:
        assert warning == (
            "controller lab/pd.py:PD takes 6.00 ms a cycle (p50) of the 10.00 ms period: "
            "lower --rate or make it faster"
        )
    else:
        assert warning is None
