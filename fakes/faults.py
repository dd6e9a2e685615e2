"""Fault injection for the emulated robot: the --fault SPEC grammar.

A spec names one device and what goes wrong with it:

    SPEC := ROLE ":" ITEM ("," ITEM)*
    ROLE := imu | left | right | drives
    ITEM := KEY "=" VALUE | EVENT "@" TIME | EVENT "=" TIME
          | "fault=" EVENT "@" TIME

Line faults (any role; on the serial line, both directions unless said):

    corrupt=P     each byte gets random bits flipped, probability P (0..1)
    drop=P        each byte is lost, probability P (0..1)
    latency=DUR   bytes to the host arrive DUR later: a pure delay, on a
                  real-time clock only
    latency_timer=DUR
                  the line is a USB-serial adapter with this latency timer
                  (FTDI: 16ms by default, 1ms at best): bytes to the host
                  wait in it until the timer expires (it restarts whenever
                  the adapter passes bytes on) or 62 of them fill a USB
                  packet, so a short reply waits up to DUR; real-time
                  clock only
    stall=T+DUR   from T, for DUR, every byte is lost (may be repeated)
    disconnect=T  from T on the line is dead: the device neither reads nor
                  writes; the host sees silence, its port stays open
    hangup=T      at T the pty closes, like a pulled USB adapter: the host's
                  reads and writes fail (pyserial raises SerialException)
                  and the port path disappears

Device settings:

    respond=DUR   the device takes DUR longer to answer each request, as a
                  slower firmware would: a drive between its end-ack and
                  its response frame (behind a gateway, the drive
                  addressed), the IMU before its reply to a command (its
                  stream is not delayed); real-time clock only. Without
                  it the emulated devices answer as fast as they can. The
                  line's latency, by contrast, delays every byte.

Device events:

    overcurrent   (left, right, drives) the drive trips into its
                  over-current fault at T
    silent        (imu) the IMU stops answering at T

TIME and DUR: a number with an optional unit, s or ms (a bare number is
seconds), counted from the start of the emulated robot. The role drives
means both drives: their shared line in gateway mode, otherwise both drive
lines. A key given again overrides the earlier value, within one spec or
across specs for the same role; stalls accumulate.

Examples: imu:corrupt=1e-3, left:fault=overcurrent@5s, imu:silent@10s,
right:drop=0.01,latency=2ms, imu:stall=3s+0.5s, drives:disconnect=20,
left:respond=2ms, drives:latency_timer=16ms.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, fields, replace
from typing import TypeVar

from fakes.errors import EmulationError

# The grammar as `twip-hil emulate --help` shows it: this text after its first paragraph.
GRAMMAR = (__doc__ or "").partition("\n\n")[2]

ROLES = ("imu", "left", "right", "drives")
DRIVE_ROLES = ("left", "right", "drives")
_EVENTS = {"overcurrent": ("overcurrent_at_s", DRIVE_ROLES), "silent": ("silent_at_s", ("imu",))}
_LINE_KEYS = ("corrupt", "drop", "latency", "latency_timer", "stall", "disconnect", "hangup")
LATENCY_TIMER_MAX_S = 0.255  # an FTDI latency timer is 1..255 ms
_DEVICE_KEYS = ("respond",)


@dataclass(frozen=True)
class LineFaults:
    """What goes wrong on one serial line. Times are seconds since the robot started."""

    corrupt_p: float = 0.0
    drop_p: float = 0.0
    latency_s: float = 0.0
    latency_timer_s: float = 0.0  # a USB adapter's (fakes.ports.UsbAdapter); 0: no adapter
    stalls: tuple[tuple[float, float], ...] = ()  # (start_s, duration_s)
    disconnect_at_s: float | None = None
    hangup_at_s: float | None = None

    def silenced(self, t_s: float) -> bool:
        """True while nothing passes the line: during a stall or after a disconnect/hang-up."""
        for at_s in (self.disconnect_at_s, self.hangup_at_s):
            if at_s is not None and t_s >= at_s:
                return True
        return any(start_s <= t_s < start_s + dur_s for start_s, dur_s in self.stalls)


@dataclass(frozen=True)
class DeviceFaults:
    """Faults inside a device, at times in seconds since the robot started."""

    overcurrent_at_s: float | None = None  # drives: trip into the over-current fault
    silent_at_s: float | None = None  # IMU: stop answering
    respond_s: float = 0.0  # extra time taken to answer each request (real-time clock only)


_Faults = TypeVar("_Faults", LineFaults, DeviceFaults)


@dataclass(frozen=True)
class FaultSpec:
    role: str
    line: LineFaults = field(default_factory=LineFaults)
    device: DeviceFaults = field(default_factory=DeviceFaults)


def parse_fault(text: str) -> FaultSpec:
    """Parse one ``--fault`` spec; raise EmulationError naming the bad part."""
    role, settings = _parse(text)
    return _apply(FaultSpec(role), settings)


def parse_faults(texts: Iterable[str]) -> dict[str, FaultSpec]:
    """Parse several specs into one per role, applying their settings in the order given."""
    merged: dict[str, FaultSpec] = {}
    for text in texts:
        role, settings = _parse(text)
        merged[role] = _apply(merged.get(role, FaultSpec(role)), settings)
    return merged


def overlay(base: _Faults, top: _Faults) -> _Faults:
    """``top`` over ``base``: its fields that differ from their defaults win; stalls add up.

    How the emulated robot combines ``drives`` with ``left``/``right``, the general below the
    particular.
    """
    changes = {}
    for f in fields(top):
        value = getattr(top, f.name)
        if f.name == "stalls":
            changes[f.name] = (*base.stalls, *value)
        elif value != f.default:
            changes[f.name] = value
    return replace(base, **changes)


_Setting = tuple[str, str, object]  # ("line" | "device", field name, value)


def _parse(text: str) -> tuple[str, list[_Setting]]:
    role, sep, items = text.partition(":")
    role = role.strip().lower()
    if not sep:
        raise EmulationError(f"fault {text!r}: expected ROLE:KEY=VALUE, e.g. imu:corrupt=1e-3")
    if role not in ROLES:
        raise EmulationError(f"fault {text!r}: unknown role {role!r} (one of {', '.join(ROLES)})")
    try:
        return role, [_parse_item(role, item.strip()) for item in items.split(",")]
    except ValueError as exc:
        raise EmulationError(f"fault {text!r}: {exc}") from None


def _apply(spec: FaultSpec, settings: list[_Setting]) -> FaultSpec:
    for section, name, value in settings:
        part = getattr(spec, section)
        if name == "stalls":
            value = (*part.stalls, value)
        spec = replace(spec, **{section: replace(part, **{name: value})})
    return spec


def _parse_item(role: str, item: str) -> _Setting:
    if not item:
        raise EmulationError("empty item (a stray comma?)")
    key, eq, value = (part.strip() for part in item.partition("="))
    key = key.lower()
    if not eq:
        event, at, when = (part.strip() for part in item.partition("@"))
        if not at:
            raise EmulationError(f"{item!r}: expected KEY=VALUE or EVENT@TIME")
        return _event(role, event.lower(), when)
    if not value:
        raise EmulationError(f"{item!r}: missing value after '='")
    if key == "fault":
        event, at, when = (part.strip() for part in value.partition("@"))
        if not at:
            raise EmulationError(f"{item!r}: expected fault=EVENT@TIME, e.g. fault=overcurrent@5s")
        return _event(role, event.lower(), when)
    if key in _EVENTS:
        return _event(role, key, value)
    if key in ("corrupt", "drop"):
        return "line", f"{key}_p", _probability(key, value)
    if key == "latency":
        return "line", "latency_s", _duration(key, value)
    if key == "latency_timer":
        timer_s = _duration(key, value)
        if not 0.0 < timer_s <= LATENCY_TIMER_MAX_S:
            raise EmulationError(f"latency_timer={value}: positive, at most 255 ms (FTDI: 1..255)")
        return "line", "latency_timer_s", timer_s
    if key == "stall":
        start, plus, length = value.partition("+")
        if not plus:
            raise EmulationError(f"stall={value!r}: expected stall=T+DURATION, e.g. stall=3s+0.5s")
        return "line", "stalls", (_duration(key, start), _duration(key, length))
    if key in ("disconnect", "hangup"):
        return "line", f"{key}_at_s", _duration(key, value)
    if key == "respond":
        return "device", "respond_s", _duration(key, value)
    known = ", ".join((*_LINE_KEYS, *_DEVICE_KEYS, *_EVENTS, "fault"))
    raise EmulationError(f"unknown key {key!r} (one of {known})")


def _event(role: str, event: str, when: str) -> _Setting:
    if event not in _EVENTS:
        raise EmulationError(f"unknown event {event!r} (one of {', '.join(_EVENTS)})")
    name, roles = _EVENTS[event]
    if role not in roles:
        raise EmulationError(f"event {event!r} applies to {', '.join(roles)}, not {role!r}")
    return "device", name, _duration(event, when)


def _number(key: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise EmulationError(f"{key}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise EmulationError(f"{key}: {text!r} is not a finite number")
    return value


def _probability(key: str, text: str) -> float:
    value = _number(key, text.strip())
    if not 0.0 <= value <= 1.0:
        raise EmulationError(f"{key}={text}: a probability must lie in 0..1")
    return value


def _duration(key: str, text: str) -> float:
    """Seconds from ``5``, ``5s`` or ``5000ms``; never negative."""
    text = text.strip()
    number, scale = text.lower(), 1.0
    if number.endswith("ms"):
        number, scale = number[:-2], 1e-3
    elif number.endswith("s"):
        number = number[:-1]
    try:
        value = _number(key, number.strip()) * scale
    except ValueError:
        raise EmulationError(
            f"{key}: {text!r} is not a time (a number, optionally with s or ms)"
        ) from None
    if value < 0.0:
        raise EmulationError(f"{key}: {text!r} is negative")
    return value
