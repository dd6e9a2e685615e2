"""The drive line's budget: turns, wire time, a USB adapter's latency timer (pure)."""

import pytest

from protocols import epos
from twip_hil import budget
from twip_hil.budget import LineRates, Turn
from twip_hil.host import config as configuration
from twip_hil.host.run import adapter_warnings

BYTE_115200_S = 10 / 115200


def test_a_transaction_moves_its_24_bytes_in_three_turns_or_one_pipelined():
    read = epos.VELOCITY_ACTUAL.read(0)
    write = epos.CURRENT_SETTING.write(0, 0)
    for request in (read, write):
        turns = budget.transaction_turns(request, pipelined=False, first=False)
        assert len(turns) == 3
        assert sum(t.host_bytes + t.device_bytes for t in turns) == 24  # 4 acks, 20 frame bytes
        (pipelined,) = budget.transaction_turns(request, pipelined=True, first=False)
        assert pipelined.host_bytes + pipelined.device_bytes == 23  # its ready-ack overlaps
    assert budget.transaction_turns(read, pipelined=False) == (Turn(1, 1), Turn(7, 2), Turn(1, 11))


@pytest.mark.parametrize(
    ("gateway", "pipelined", "turns"),
    [(False, False, 6), (False, True, 2), (True, False, 12), (True, True, 4)],
)
def test_a_cycle_is_two_transactions_a_drive_line_four_on_a_gateway(gateway, pipelined, turns):
    cycle = budget.cycle_turns(gateway=gateway, pipelined=pipelined)
    assert len(cycle) == turns
    # the 16 ms timer: one turn each, whatever the baud
    assert budget.cycle_s(cycle, 115200, latency_timer_s=0.016) == pytest.approx(0.016 * turns)


def test_a_turn_longer_than_the_timer_waits_for_the_next_expiry():
    assert budget.turn_s(Turn(1, 1), 115200, latency_timer_s=0.001) == pytest.approx(0.001)
    long = Turn(1, 11)  # 1.04 ms at 115200
    assert budget.turn_s(long, 115200) == pytest.approx(12 * BYTE_115200_S)
    assert budget.turn_s(long, 115200, latency_timer_s=0.001) == pytest.approx(0.002)
    assert budget.turn_s(long, 115200, allowance_s=0.0003) == pytest.approx(
        12 * BYTE_115200_S + 0.0003
    )


def test_the_allowance_of_a_measured_transaction_gives_its_time_back():
    turns = budget.transaction_turns(epos.VELOCITY_ACTUAL.read(0), pipelined=False)
    measured_s = budget.cycle_s(turns, 38400, allowance_s=0.0004)
    assert budget.allowance_s(measured_s, 38400) == pytest.approx(0.0004)
    assert budget.allowance_s(0.0001, 38400) == 0.0  # faster than the wire: no allowance


def test_line_rates_hold_the_io_in_a_share_of_the_period():
    rates = budget.line_rates(gateway=True, baud=115200)
    wire_s = 95 * BYTE_115200_S  # 12 turns of a gateway's cycle
    assert rates.documented_hz == pytest.approx(budget.IO_SHARE / wire_s)
    assert rates.pipelined_hz > rates.documented_hz


@pytest.mark.parametrize(
    ("rates", "chosen"),
    [
        (LineRates(120.0, 150.0), (100.0, False)),  # documented holds the target
        (LineRates(80.0, 104.0), (100.0, True)),  # only pipelined requests make it possible
        (LineRates(62.2, 78.6), (60.0, False)),  # neither: what the documented one holds
        (LineRates(7.3, 21.9), (7.0, False)),
        (LineRates(100.0, 100.0), (100.0, False)),
    ],
)
def test_choose_pipelines_only_where_that_makes_the_rate_possible(rates, chosen):
    assert budget.choose(rates, 100.0) == chosen


def test_round_down_to_rates_worth_writing():
    assert [budget.round_down_hz(r) for r in (174.9, 99.9, 62.2, 18.75, 9.99, 0.3)] == [
        170.0, 95.0, 60.0, 18.0, 9.0, 1.0,
    ]  # fmt: skip


def test_an_adapter_warning_names_the_rates_each_handshake_holds():
    warn = budget.adapter_warning(
        "/dev/ttyUSB1", 16, gateway=False, baud=115200, rate_hz=100, pipelined=False
    )
    assert warn is not None and warn.startswith("/dev/ttyUSB1: its USB adapter's 16 ms")
    assert "6 turns a cycle wait at least 96 ms" in warn
    assert "holds 6 Hz with the documented handshake, 18 Hz pipelined" in warn
    assert "echo 1 > /sys/bus/usb-serial/devices/ttyUSB1/latency_timer" in warn
    one_ms = budget.adapter_warning(
        "/dev/ttyUSB1", 1, gateway=False, baud=115200, rate_hz=100, pipelined=False
    )
    assert one_ms is not None and "over 60 % of the 10.0 ms period" in one_ms
    # with half a millisecond a turn, most turns take two timers: 10 ms, 6 ms pipelined
    assert "holds 60 Hz with the documented handshake, 100 Hz pipelined" in one_ms
    assert "echo" not in one_ms  # 1 ms is as low as it goes
    assert (
        budget.adapter_warning(
            "/dev/ttyUSB1", 1, gateway=False, baud=115200, rate_hz=100, pipelined=True
        )
        is None
    )
    assert (
        budget.adapter_warning(
            "/dev/pts/3", None, gateway=True, baud=115200, rate_hz=100, pipelined=False
        )
        is None
    )


def test_run_warns_of_each_drive_adapter_whose_timer_the_rate_outruns():
    ports = {"imu": "/dev/ttyUSB0", "left": "/dev/ttyUSB1", "right": "/dev/ttyUSB2"}
    config = configuration.load(
        None,
        {
            "imu": {"port": ports["imu"]},
            "drives": {"left_port": ports["left"], "right_port": ports["right"]},
        },
    )
    timers_ms = {"/dev/ttyUSB0": 16, "/dev/ttyUSB1": 16}  # the IMU's streams: no turns
    (warning,) = adapter_warnings(config, ports, timers_ms.get)
    assert warning.startswith("left: /dev/ttyUSB1: its USB adapter's 16 ms latency timer")
    assert adapter_warnings(config, ports, lambda path: None) == []
