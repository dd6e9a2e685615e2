"""What rate a drive line can hold: a cycle's EPOS transactions as the host's turns, each its
bytes on the wire plus what a turn costs beyond them, or, through a USB adapter, rounded up to
the adapter's latency timer. Pure arithmetic, shared by ``probe`` (the rate it writes, its
warnings), ``run`` (its warning at open), the summary's rate warning and the benchmarks, so
all say the same; a leaf of the package, below the log and the host.

A cycle moves, per drive, one WriteObject (the setpoint) and one ReadObject (the velocity, or
the statusword or actual current in its place, the same size): two transactions on a line of
its own, four on a gateway's line. A turn is one wait of the host: it writes, then waits for
the device's bytes. The documented handshake has three a transaction (the ready-ack; the
end-ack with the response opcode behind it; the rest of the response), pipelined requests one
(the request and the ack of the response written at once, docs/protocols.md).

Through an FTDI adapter a turn lasts whole latency timers: the adapter passes the reply on at
the first expiry after it is in, and its timer restarted when it passed the host the bytes that
started the turn (``fakes.ports.UsbAdapter`` emulates it). So a 16 ms timer holds one turn per
16 ms, whatever the baud.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

from protocols import BITS_PER_BYTE, epos

IO_SHARE = 0.6  # the cycle's serial I/O may fill this share of the period: the rest is the
# host's own work (the IMU, the law, the log: 1.5-3 ms a cycle on a 2-core PC) and the spread
# of the I/O itself (a quiet 2-core PC at 100 Hz, I/O 60 % of the period: 1-3 % overruns)
NOMINAL_TURN_S = 0.0005  # a turn's cost beyond its wire time where none was measured: the
# device's reaction and both sides' wake-ups (the emulated robot here: p50 0.1 ms, p90 0.4 ms;
# a real EPOS's is unmeasured). Through a 1 ms timer it decides whether a turn takes one or two.
_SETPOINT = epos.CURRENT_SETTING.write(0, 0)
_READ_BACK = epos.VELOCITY_ACTUAL.read(0)
_RESPONSES = {
    type(_SETPOINT): len(epos.WriteObjectResponse(0).encode()),
    type(_READ_BACK): len(epos.ReadObjectResponse(0).encode()),
}


@dataclass(frozen=True)
class Turn:
    """One wait of the host: the bytes it writes, then the device's bytes it waits for."""

    host_bytes: int
    device_bytes: int

    def wire_s(self, baud: int) -> float:
        return (self.host_bytes + self.device_bytes) * BITS_PER_BYTE / baud


def transaction_turns(
    request: epos.ReadObject | epos.WriteObject, *, pipelined: bool, first: bool = True
) -> tuple[Turn, ...]:
    """The host's turns of one transaction. Not ``first`` in its cycle, its opcode goes with
    the end-ack of the one before. Pipelined, the ready-ack comes while the host is still
    sending, so only the end-ack and the response are waited for."""
    frame, response = len(request.encode()), _RESPONSES[type(request)]
    end_ack = 0 if first else 1
    if pipelined:
        return (Turn(end_ack + frame + 1, 1 + response),)
    return (Turn(end_ack + 1, 1), Turn(frame - 1, 2), Turn(1, response - 1))


def cycle_turns(*, gateway: bool, pipelined: bool) -> tuple[Turn, ...]:
    """The turns of one cycle on the busiest drive line (the two drive lines of a robot
    without a gateway are served at once, so a cycle costs one line's time)."""
    requests = (_SETPOINT, _READ_BACK) * (2 if gateway else 1)
    return tuple(
        turn
        for i, request in enumerate(requests)
        for turn in transaction_turns(request, pipelined=pipelined, first=i == 0)
    )


def turn_s(
    turn: Turn, baud: int, *, latency_timer_s: float = 0.0, allowance_s: float = 0.0
) -> float:
    """How long a turn takes: its wire time and ``allowance_s`` (the device's reaction, both
    sides' wake-ups), through an adapter whole latency timers of it, one at least."""
    busy_s = turn.wire_s(baud) + allowance_s
    if latency_timer_s <= 0.0:
        return busy_s
    return latency_timer_s * max(1, math.ceil(busy_s / latency_timer_s - 1e-9))


def cycle_s(
    turns: Sequence[Turn], baud: int, *, latency_timer_s: float = 0.0, allowance_s: float = 0.0
) -> float:
    """The serial I/O of a cycle of ``turns`` (``turn_s`` each)."""
    return sum(
        turn_s(t, baud, latency_timer_s=latency_timer_s, allowance_s=allowance_s) for t in turns
    )


def allowance_s(transaction_s: float, baud: int) -> float:
    """What each turn cost beyond its wire time in a measured ReadObject with the documented
    handshake (its first in a cycle): the device's reaction and both sides' wake-ups, and
    an adapter's latency timer if there is one. Never negative."""
    turns = transaction_turns(_READ_BACK, pipelined=False)
    wire_s = sum(t.wire_s(baud) for t in turns)
    return max(0.0, (transaction_s - wire_s) / len(turns))


def held_rate_hz(io_s: float, share: float = IO_SHARE) -> float:
    """The highest rate whose period holds ``io_s`` of serial I/O in ``share`` of it."""
    return share / io_s if io_s > 0 else math.inf


def round_down_hz(rate_hz: float) -> float:
    """A rate to write and say: down to a multiple of 10 Hz from 100 Hz up, of 5 Hz from
    20 Hz, of 1 Hz below (1 Hz at least)."""
    step = 10 if rate_hz >= 100 else 5 if rate_hz >= 20 else 1
    return float(max(1, step * math.floor(rate_hz / step)))


@dataclass(frozen=True)
class LineRates:
    """The rates a drive line holds (``held_rate_hz``) with each handshake."""

    documented_hz: float
    pipelined_hz: float

    def held_hz(self, pipelined: bool) -> float:
        return self.pipelined_hz if pipelined else self.documented_hz


def line_rates(
    *, gateway: bool, baud: int, latency_timer_s: float = 0.0, allowance_s: float = 0.0
) -> LineRates:
    """What a drive line holds with the documented handshake and with pipelined requests."""

    def held(pipelined: bool) -> float:
        turns = cycle_turns(gateway=gateway, pipelined=pipelined)
        io_s = cycle_s(turns, baud, latency_timer_s=latency_timer_s, allowance_s=allowance_s)
        return held_rate_hz(io_s)

    return LineRates(held(False), held(True))


def choose(rates: LineRates, target_hz: float) -> tuple[float, bool]:
    """(rate_hz, pipelined) to configure: ``target_hz`` with the documented handshake if it
    holds it; else with pipelined requests if they do (whether EPOS firmware takes them is
    unconfirmed, so only where they make the rate possible); else the rate the documented
    handshake holds, rounded down."""
    if rates.documented_hz >= target_hz:
        return target_hz, False
    if rates.pipelined_hz >= target_hz:
        return target_hz, True
    return min(target_hz, round_down_hz(rates.documented_hz)), False


def adapter_warning(
    port: str,
    latency_timer_ms: float | None,
    *,
    gateway: bool,
    baud: int,
    rate_hz: float,
    pipelined: bool,
) -> str | None:
    """One line when ``port``'s adapter's latency timer alone leaves ``rate_hz`` out of reach
    with the handshake asked (its turns a cycle, each whole timers of its wire time, fill
    more than ``IO_SHARE`` of the period), naming the rates each handshake holds with turns
    of ``NOMINAL_TURN_S`` beyond their wire time; None otherwise."""
    if not latency_timer_ms:
        return None
    timer_s = latency_timer_ms / 1000
    turns = cycle_turns(gateway=gateway, pipelined=pipelined)
    io_s = cycle_s(turns, baud, latency_timer_s=timer_s)
    period_s = 1.0 / rate_hz
    if io_s <= IO_SHARE * period_s:
        return None
    rates = line_rates(
        gateway=gateway, baud=baud, latency_timer_s=timer_s, allowance_s=NOMINAL_TURN_S
    )
    handshake = "pipelined requests'" if pipelined else "the documented handshake's"
    fill = (
        f"more than the {1000 * period_s:.1f} ms period of {rate_hz:g} Hz"
        if io_s > period_s
        else f"over {100 * IO_SHARE:.0f} % of the {1000 * period_s:.1f} ms period of "
        f"{rate_hz:g} Hz, too little left for the host"
    )
    text = (
        f"{port}: its USB adapter's {latency_timer_ms:g} ms latency timer: {handshake} "
        f"{len(turns)} turns a cycle wait at least {1000 * io_s:.0f} ms for it, {fill}; the "
        f"line holds {round_down_hz(rates.documented_hz):g} Hz with the documented handshake, "
        f"{round_down_hz(rates.pipelined_hz):g} Hz pipelined ([drives] pipeline = true)"
    )
    if latency_timer_ms > 1:
        device = os.path.basename(os.path.realpath(port))
        text += f"; a 1 ms timer: echo 1 > /sys/bus/usb-serial/devices/{device}/latency_timer"
    return text
