"""``replay --verify``: recompute what the log says from what the log recorded.

(a) Every raw serial stream is decoded again with ``protocols`` and compared with the decoded
topics: /serial/imu through ``gx1.ReplyParser`` against /imu, each drive line through
``epos.Sniffer`` against /drive/<side>/command and /drive/<side>/state. Each logged message
must match, in order, a decoded one (the log holds more traffic than it publishes: set-up,
retries, shut-down): an /imu sample equal in every field to a later 0x31 frame; a setpoint or
a read-back equal to the last one the drive acknowledged on the line since that topic's
previous message, in the order recorded (the loop records them after each exchange).
(b) The controller is re-run from every logged /control input with the logged parameters and
weights, and its torque compared bit for bit with the logged ``tau_asked_Nm``.
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from protocols import epos, gx1
from twip_hil.controller import HInfWeights, make_controller
from twip_hil.logread import Log, LogError
from twip_hil.model import TwipParams


@dataclass(frozen=True)
class Mismatch:
    """The first place where the log disagrees with a recomputation."""

    topic: str
    t_s: float
    what: str
    logged: Any
    recomputed: Any
    source: str = "recomputed"

    def line(self) -> str:
        return (
            f"{self.topic} at t = {self.t_s:.6f} s: {self.what} logged {self.logged!r}, "
            f"{self.source} {self.recomputed!r}"
        )


@dataclass
class Verification:
    checks: list[str] = field(default_factory=list)  # what was compared, one line each
    mismatch: Mismatch | None = None


def _bits(value: Any) -> bytes | None:
    """The float64 bit pattern, so that -0.0 != 0.0 and NaN == NaN; None for JSON null."""
    if value is None:
        return None
    try:
        return struct.pack("<d", value)
    except (TypeError, struct.error):
        return b"not a number: " + repr(value).encode()


def _same_bits(logged: Any, recomputed: float) -> bool:
    if logged is None:  # the recorder writes a non-finite float as null
        return not math.isfinite(recomputed)
    return _bits(logged) == _bits(recomputed)


def logged_params(log: Log) -> Any:
    """The TwipParams of the run metadata."""
    return _from_metadata(log, "params", TwipParams)


def logged_weights(log: Log) -> Any:
    """The HInfWeights of the run metadata."""
    return _from_metadata(log, "weights", HInfWeights)


def _from_metadata(log: Log, key: str, cls: Any) -> Any:
    text = log.run.get(key)
    if text is None:
        raise LogError(f"{log.path.name}: the run metadata has no {key}")
    try:
        return cls(**json.loads(text))
    except (ValueError, TypeError) as error:
        raise LogError(f"{log.path.name}: the run metadata's {key} are unusable: {error}") from None


def verify_controller(log: Log) -> tuple[list[str], Mismatch | None]:
    """Recompute every /control tau_asked_Nm from its logged inputs, bit for bit."""
    params = logged_params(log)
    weights = logged_weights(log) if "weights" in log.run else None
    controllers: dict[str, Any] = {}
    control = log.messages("/control")
    for t, m in control:
        name = m.get("controller")
        try:
            ctrl = controllers.get(name) or controllers.setdefault(
                name, make_controller(name, params, weights)
            )
            tau = ctrl.torque(
                m["theta_rad"], m["theta_dot_rad_s"], m["phi_dot_rad_s"], m["phi_dot_ref_rad_s"]
            )
        except (KeyError, TypeError, ValueError) as error:
            return [], Mismatch("/control", t, "inputs", m, f"no torque: {error}")
        if not _same_bits(m.get("tau_asked_Nm"), tau):
            return [], Mismatch("/control", t, "tau_asked_Nm", m.get("tau_asked_Nm"), tau)
    if not control:
        return [], None
    names = ", ".join(sorted(str(n) for n in controllers))
    return [f"/control: {len(control)} torques recomputed bit for bit ({names})"], None


def _same(logged: Any, decoded: Any) -> bool:
    """Equal field by field, floats bit for bit."""
    if isinstance(decoded, dict):
        return (
            isinstance(logged, dict)
            and logged.keys() == decoded.keys()
            and all(_same(logged[k], v) for k, v in decoded.items())
        )
    if isinstance(decoded, list | tuple):
        return (
            isinstance(logged, list)
            and len(logged) == len(decoded)
            and all(_same(a, b) for a, b in zip(logged, decoded, strict=True))
        )
    if isinstance(decoded, float):
        return _same_bits(logged, decoded)
    return type(logged) is type(decoded) and logged == decoded


def _first_difference(logged: Any, decoded: dict[str, Any]) -> tuple[str, Any, Any]:
    """The first field (name, logged, decoded) in which a logged message differs."""
    if not isinstance(logged, dict):
        return "sample", logged, decoded
    for key, value in decoded.items():
        if not _same(logged.get(key), value):
            return key, logged.get(key), value
    extra = sorted(set(logged) - set(decoded))
    return "fields", extra, sorted(decoded)


def _imu_frames(log: Log) -> list[dict[str, Any]]:
    """The 0x31 samples in the IMU's raw traffic, decoded as the host driver decodes them:
    host bytes tell the parser what to expect, the EEPROM gain scales read at set-up apply
    from then on."""
    gain_names = {
        gx1.EepromAddress.ACCEL_GAIN_SCALE: "accel",
        gx1.EepromAddress.GYRO_GAIN_SCALE: "gyro",
        gx1.EepromAddress.MAG_GAIN_SCALE: "mag",
    }
    parser = gx1.ReplyParser()
    gains: dict[str, int] = {}
    frames = []
    for _, direction, _, data in log.serial("imu"):
        if direction == "tx":
            parser.sent(data)
            continue
        for reply in parser.feed(data):
            if type(reply) is gx1.EulerAccelRate:
                frames.append(
                    {
                        "roll_rad": reply.roll_rad,
                        "pitch_rad": reply.pitch_rad,
                        "yaw_rad": reply.yaw_rad,
                        "accel_mps2": list(reply.accel_mps2),
                        "rate_rad_s": list(reply.rate_rad_s),
                        "timer_ticks": reply.timer_ticks,
                    }
                )
            elif isinstance(reply, gx1.EepromValue) and reply.address in gain_names:
                gains[gain_names[reply.address]] = reply.value
                if len(gains) == len(gain_names):
                    with contextlib.suppress(gx1.Gx1Error, ValueError):  # the driver stops too
                        parser.gains = gx1.GainScales(**gains)
    return frames


def verify_imu(log: Log) -> tuple[list[str], Mismatch | None]:
    samples = log.messages("/imu")
    if not samples or not log.raw.get("/serial/imu/rx"):
        return [], None
    frames = _imu_frames(log)
    next_frame = 0
    for t, logged in samples:
        match = next((i for i in range(next_frame, len(frames)) if _same(logged, frames[i])), None)
        if match is None:
            ticks = logged.get("timer_ticks")
            later = frames[next_frame:]
            closest = next((f for f in later if f["timer_ticks"] == ticks), None)
            if closest is None:
                closest = later[0] if later else None
            if closest is None:
                what, a, b = "sample", logged, "no further 0x31 frame"
            else:
                what, a, b = _first_difference(logged, closest)
            return [], Mismatch("/imu", t, f"{what} vs /serial/imu/rx", a, b, "decoded")
        next_frame = match + 1
    return [f"/imu: {len(samples)} samples equal to 0x31 frames decoded from /serial/imu"], None


@dataclass
class _DriveTraffic:
    """Acknowledged values on one drive's line: (n-th message of the answer, value)."""

    line: str = ""
    command: list[tuple[int, int]] = field(default_factory=list)
    velocity: list[tuple[int, int]] = field(default_factory=list)
    statusword: list[tuple[int, int]] = field(default_factory=list)
    current: list[tuple[int, int]] = field(default_factory=list)


def _drive_sides(log: Log, role: str) -> Callable[[int], str | None]:
    """Which drive (left/right) a node id on the line ``role`` is."""
    if role in ("left", "right"):
        return lambda node_id: role
    try:
        drives = json.loads(log.run.get("config", "{}")).get("drives", {})
        nodes = {int(drives.get("left_node", 1)): "left", int(drives.get("right_node", 2)): "right"}
    except (ValueError, TypeError, AttributeError):
        nodes = {1: "left", 2: "right"}
    return nodes.get


def _drive_traffic(log: Log, role: str, traffic: dict[str, _DriveTraffic]) -> None:
    """Add the acknowledged setpoints and read-backs on the line ``role`` to ``traffic``."""
    side_of = _drive_sides(log, role)
    reads = {
        (e.index, e.subindex): (name, e)
        for name, e in (
            ("velocity", epos.VELOCITY_ACTUAL),
            ("statusword", epos.STATUSWORD),
            ("current", epos.CURRENT_ACTUAL),
        )
    }
    setting = (epos.CURRENT_SETTING.index, epos.CURRENT_SETTING.subindex)
    sniffer = epos.Sniffer()
    request = None
    for n, direction, t, data in log.serial(role):
        frames = sniffer.feed_tx(data, t) if direction == "tx" else sniffer.feed_rx(data, t)
        for frame in frames:
            if frame.direction == "tx":
                request = frame.message
                continue
            response, asked, request = frame.message, request, None
            if response is None or not getattr(response, "ok", False) or asked is None:
                continue
            side = side_of(getattr(asked, "node_id", -1))
            if side is None:
                continue
            drive = traffic.setdefault(side, _DriveTraffic(line=f"/serial/{role}"))
            key = (getattr(asked, "index", None), getattr(asked, "subindex", None))
            if isinstance(asked, epos.WriteObject) and key == setting:
                value = epos.CURRENT_SETTING.dtype.decode_written(asked.data)
                if value is not None:
                    drive.command.append((n, value))
            elif isinstance(asked, epos.ReadObject) and key in reads:
                name, entry = reads[key]
                getattr(drive, name).append((n, entry.decode(response.data)))


class _Cursor:
    """Walks one decoded sequence alongside a topic recorded after it: a message's value is
    the last one acknowledged since the topic's previous message, each used once."""

    def __init__(self, values: list[tuple[int, int]]) -> None:
        self.values = values
        self.i = 0

    def take(self, before: int) -> int | None:
        value = None
        while self.i < len(self.values) and self.values[self.i][0] < before:
            value = self.values[self.i][1]
            self.i += 1
        return value


def verify_drives(log: Log) -> tuple[list[str], Mismatch | None]:
    roles = sorted(
        {t.split("/")[2] for t in log.raw if t.startswith("/serial/")} & {"left", "right", "drives"}
    )
    if not roles:
        return [], None
    traffic: dict[str, _DriveTraffic] = {}
    for role in roles:
        _drive_traffic(log, role, traffic)
    lines = []
    for side in ("left", "right"):
        commands = log.ordered(f"/drive/{side}/command")
        states = log.ordered(f"/drive/{side}/state")
        if not (commands or states):
            continue
        decoded = traffic.get(side, _DriveTraffic())
        command = _Cursor(decoded.command)
        for n, t, m in commands:
            value = command.take(n)
            if value != m.get("current_mA"):
                topic = f"/drive/{side}/command"
                logged = m.get("current_mA")
                return [], Mismatch(topic, t, "current_mA vs the line", logged, value, "decoded")
        cursors = {
            "velocity_rpm": _Cursor(decoded.velocity),
            "statusword": _Cursor(decoded.statusword),
            "current_mA": _Cursor(decoded.current),
        }
        for n, t, m in states:
            for name, cursor in cursors.items():
                value = cursor.take(n)
                logged = m.get(name)
                if (logged is not None or name == "velocity_rpm") and value != logged:
                    topic = f"/drive/{side}/state"
                    return [], Mismatch(topic, t, f"{name} vs the line", logged, value, "decoded")
        lines.append(
            f"/drive/{side}: {len(commands)} setpoints and {len(states)} read-backs equal to the "
            f"EPOS frames decoded from {decoded.line or 'no line'}"
        )
    return lines, None


def verify(log: Log) -> Verification:
    """Every check --verify runs, stopping at the first mismatch."""
    result = Verification()
    for check in (verify_imu, verify_drives, verify_controller):
        lines, mismatch = check(log)
        result.checks.extend(lines)
        if mismatch is not None:
            result.mismatch = mismatch
            break
    return result
