"""``replay --verify``: recompute what the log says from what the log recorded.

(a) Every raw serial stream is decoded again with ``protocols`` and compared with the decoded
topics: /serial/imu through ``gx1.ReplyParser`` against /imu, each drive line through
``epos.Sniffer`` against /drive/<side>/command (setpoints, and the shutdown's controlword) and
/drive/<side>/state. Each logged message must match, in order, a decoded one (the log holds
more traffic than it publishes: set-up, retries, shut-down): an /imu sample equal in every
field to a later 0x31 frame; a setpoint or a read-back equal to the last one the drive
acknowledged on the line since that topic's previous message, in the order recorded (the loop
and the shutdown record them after each exchange). Beside a transaction the loop reported as
failed, a message with no decodable frame is counted as unverifiable rather than failed; a
decoded value that differs always fails.
(b) The controller is re-run from every logged /control input with the logged parameters and
weights (a user's controller: its recorded SPEC and options, refused if its source changed),
and its torque compared bit for bit with the logged ``tau_asked_Nm``.
"""

from __future__ import annotations

import bisect
import contextlib
import itertools
import math
import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocols import epos, gx1
from twip_hil.control import loading
from twip_hil.control.controller import Evaluating, make_controller
from twip_hil.record import forked
from twip_hil.record.logread import Log, LogError, collector_paused
from twip_hil.record.messages import event_category, imu_message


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


def logged_controller(log: Log) -> Evaluating | None:
    """The controller the run metadata records, built again as it ran; None for a log from
    before controllers were recorded (its /control names the built-ins it ran).

    LogError when it cannot be built again, or its source is not the one that ran: a
    verification against other code would say nothing about the run.
    """
    run = log.run
    if run.controller_source is None:
        return None
    spec = run.need("controller")
    try:
        controller, source = loading.build(
            loading.logged_spec(spec, run.controller_source),
            run.twip_params(),
            run.need("rate_hz"),
            run.need("controller_options"),
        )
    except loading.ControllerSpecError as error:
        raise LogError(f"--verify cannot re-run the controller that ran: {error}") from None
    change = source.changes_since(run.controller_source)
    if change is not None:
        raise LogError(
            f"--verify: controller {spec}: {change}; it checks a log only against the code that ran"
        )
    return controller


def verify_controller(
    log: Log, controller: Evaluating | None = None
) -> tuple[list[str], Mismatch | None]:
    """Recompute every /control tau_asked_Nm from its logged inputs, bit for bit: with
    ``controller`` (``logged_controller``, reset, then fed every cycle in order, as the loop
    did), or for an older log with the built-in each message names."""
    control = log.messages("/control")
    if not control:
        return [], None
    if controller is not None:
        reset = getattr(controller, "reset", None)
        if callable(reset):
            reset()
        controllers: dict[str, Any] = {controller.name: controller}
    else:
        params = log.run.twip_params()
        controllers = {}
    for t, m in control:
        name = m.get("controller")
        try:
            ctrl = controllers.get(name)
            if ctrl is None:
                if controller is not None:
                    return [], Mismatch("/control", t, "controller", name, controller.name)
                weights = log.run.hinf_weights() if name == "hinf" else None
                ctrl = controllers[name] = make_controller(name, params, weights)
            tau = ctrl.evaluate(
                m["theta_rad"], m["theta_dot_rad_s"], m["phi_dot_rad_s"], m["phi_dot_ref_rad_s"]
            )[0]
        except LogError:  # the run metadata lacks what the controller needs
            raise
        except (KeyError, TypeError, ValueError) as error:
            return [], Mismatch("/control", t, "inputs", m, f"no torque: {error}")
        except Exception as error:  # the user's controller, run again on the logged inputs
            return [], Mismatch(
                "/control", t, "tau_asked_Nm", m, f"{type(error).__name__}: {error}"
            )
        if not _same_bits(m.get("tau_asked_Nm"), tau):
            return [], Mismatch("/control", t, "tau_asked_Nm", m.get("tau_asked_Nm"), tau)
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


def _imu_frames(log: Log) -> list[gx1.EulerAccelRate]:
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
                frames.append(reply)
            elif isinstance(reply, gx1.EepromValue) and reply.address in gain_names:
                gains[gain_names[reply.address]] = reply.value
                if len(gains) == len(gain_names):
                    with contextlib.suppress(gx1.Gx1Error, ValueError):  # the driver stops too
                        parser.gains = gx1.GainScales(**gains)
    return frames


def _frame_key(reply: gx1.EulerAccelRate) -> tuple[bytes, int] | None:
    """``_imu_key`` of ``imu_message(reply)``, made from the reply: None unless every
    float is finite (a NaN's bits say nothing of how the log spells it)."""
    numbers = (reply.roll_rad, reply.pitch_rad, reply.yaw_rad, *reply.accel_mps2, *reply.rate_rad_s)
    if not all(map(math.isfinite, numbers)):
        return None
    return _IMU_FLOATS.pack(*numbers), reply.timer_ticks


_IMU_FIELDS = frozenset(
    ("roll_rad", "pitch_rad", "yaw_rad", "accel_mps2", "rate_rad_s", "timer_ticks")
)
_IMU_FLOATS = struct.Struct("<9d")


def _imu_numbers(sample: dict[str, Any]) -> tuple[Any, ...]:
    accel, rate = sample["accel_mps2"], sample["rate_rad_s"]
    return (sample["roll_rad"], sample["pitch_rad"], sample["yaw_rad"], *accel, *rate)


def _imu_key(sample: Any) -> tuple[bytes, int] | None:
    """An /imu sample laid out as a decoded frame is, as (its nine floats' bits, its timer):
    for a frame of finite floats, equal keys are what ``_same`` means, in one C call instead
    of eleven of it. None for any other layout, which only ``_same`` can judge."""
    if type(sample) is not dict or sample.keys() != _IMU_FIELDS:
        return None
    accel, rate, ticks = sample["accel_mps2"], sample["rate_rad_s"], sample["timer_ticks"]
    if type(accel) is not list or type(rate) is not list or type(ticks) is not int:
        return None
    if len(accel) != 3 or len(rate) != 3:
        return None
    try:
        return _IMU_FLOATS.pack(*_imu_numbers(sample)), ticks
    except (TypeError, struct.error, OverflowError):
        return None


def verify_imu(log: Log) -> tuple[list[str], Mismatch | None]:
    samples = log.messages("/imu")
    if not samples or not log.raw.get("/serial/imu/rx"):
        return [], None
    frames = _imu_frames(log)
    keys = list(map(_frame_key, frames))
    next_frame = 0
    for t, logged in samples:
        key = _imu_key(logged)
        match = next(
            (
                i
                for i in range(next_frame, len(frames))
                if (key == keys[i] if key and keys[i] else _same(logged, imu_message(frames[i])))
            ),
            None,
        )
        if match is None:
            ticks = logged.get("timer_ticks")
            later = frames[next_frame:]
            closest = next((f for f in later if f.timer_ticks == ticks), None)
            if closest is None:
                closest = later[0] if later else None
            if closest is None:
                what, a, b = "sample", logged, "no further 0x31 frame"
            else:
                what, a, b = _first_difference(logged, imu_message(closest))
            return [], Mismatch("/imu", t, f"{what} vs /serial/imu/rx", a, b, "decoded")
        next_frame = match + 1
    return [f"/imu: {len(samples)} samples equal to 0x31 frames decoded from /serial/imu"], None


@dataclass
class _DriveTraffic:
    """Acknowledged values on one drive's line: (n-th message of the answer, value)."""

    line: str = ""
    command: set[tuple[int, int]] = field(default_factory=set)
    controlword: set[tuple[int, int]] = field(default_factory=set)
    velocity: set[tuple[int, int]] = field(default_factory=set)
    statusword: set[tuple[int, int]] = field(default_factory=set)
    current: set[tuple[int, int]] = field(default_factory=set)


def _drive_sides(log: Log, role: str) -> Callable[[int], str | None]:
    """Which drive (left/right) a node id on the line ``role`` is."""
    if role in ("left", "right"):
        return lambda node_id: role
    run = log.run
    left, right = (run.need_config("drives", f"{side}_node", int) for side in ("left", "right"))
    return {left: "left", right: "right"}.get


def _device_clock(
    chunks: list[tuple[int, str, float, bytes]],
) -> list[tuple[int, str, float, bytes]]:
    """The chunks stamped with a clock that runs only while the host is silent: it moves
    on at each host chunk by the time since the chunk before (numpy's running sum adds in
    the same order as a loop would).

    The drive's frame timeout starts when it acts (its ready-ack, its response), which the
    host sees late when the drive is slow: on the host's clock the sniffer would drop a
    request that a slow drive still took. Neither clock is right when the host gives up
    and retries just as a late ack arrives; ``_drive_traffic`` decodes with both.
    """
    if not chunks:
        return []
    places, directions, times, datas = zip(*chunks, strict=True)
    t_s = np.array(times, dtype=np.float64)
    steps = np.maximum(0.0, np.diff(t_s, prepend=t_s[0]))
    host = np.array(list(map("tx".__eq__, directions)), dtype=bool)
    device_s = np.cumsum(np.where(host, steps, 0.0))
    return list(zip(places, directions, device_s.tolist(), datas, strict=True))


def line_traffic(log: Log, role: str) -> dict[str, _DriveTraffic]:
    """The acknowledged setpoints and read-backs on the line ``role``, by drive side: what
    ``epos.Sniffer`` decodes with the host's clock or the drive's.

    The clocks matter only where a partial frame grows too old on one of them: the drive's
    clock never runs ahead of the host's, so when the host's clock runs forward and its decode
    dropped no partial frame, the drive's would decode the same frames and is not run.
    """
    traffic: dict[str, _DriveTraffic] = {}
    chunks = log.serial(role)
    stale_drops = _sniff(log, role, chunks, traffic)
    times = [c[2] for c in chunks]
    monotonic = all(map(operator.le, times, itertools.islice(times, 1, None)))
    if stale_drops or not monotonic:
        _sniff(log, role, _device_clock(chunks), traffic)
    return traffic


def _sniff(
    log: Log,
    role: str,
    chunks: list[tuple[int, str, float, bytes]],
    traffic: dict[str, _DriveTraffic],
) -> int:
    """One decode of the line's ``chunks`` into ``traffic``; returns the sniffer's stale drops."""
    side_of = _drive_sides(log, role)
    written = {  # what an acknowledged write records: the value it carries
        (e.index, e.subindex): (name, e.dtype.decode_written)
        for name, e in (("command", epos.CURRENT_SETTING), ("controlword", epos.CONTROLWORD))
    }
    answered = {  # what an answered read records: the value in the answer
        (e.index, e.subindex): (name, e.decode)
        for name, e in (
            ("velocity", epos.VELOCITY_ACTUAL),
            ("statusword", epos.STATUSWORD),
            ("current", epos.CURRENT_ACTUAL),
        )
    }
    sniffer = epos.Sniffer()  # it follows the drive's frame timeout where the host sets it
    request = None
    for n, frame in sniffer.feed(chunks):
        message = frame.message
        if frame.direction == "tx":
            request = message
            continue
        asked, request = request, None
        if message is None or asked is None or not getattr(message, "ok", False):
            continue
        side = side_of(getattr(asked, "node_id", -1))
        if side is None:
            continue
        drive = traffic.get(side)
        if drive is None:
            drive = traffic[side] = _DriveTraffic(line=f"/serial/{role}")
        kind = type(asked)
        if kind is epos.WriteObject:
            found, data = written.get((asked.index, asked.subindex)), asked.data
        elif kind is epos.ReadObject:
            found, data = answered.get((asked.index, asked.subindex)), message.data
        else:
            continue
        if found is not None and (value := found[1](data)) is not None:
            getattr(drive, found[0]).add((n, value))
    return sniffer.stale_drops


class _Cursor:
    """Walks one decoded sequence alongside a topic recorded after it: a message's value is
    the last one acknowledged since the topic's previous message, each used once."""

    def __init__(self, values: set[tuple[int, int]]) -> None:
        self.values = sorted(values)
        self.places = [n for n, _ in self.values]
        self.i = 0

    def take(self, before: int) -> int | None:
        end = bisect.bisect_left(self.places, before, self.i)
        if end == self.i:
            return None
        self.i = end
        return self.values[end - 1][1]


class _LineErrors:
    """Where and when the loop reported a failed transaction on a line.

    After one, the passive decode may pair nothing for a while: a partial frame left by a
    lost byte holds the sniffer, as it holds the drive, for the drive's frame timeout, and
    the late answer the host drained before its retry can swallow the next request's frames.
    ``recent`` covers that frame timeout and two periods after the error.
    """

    def __init__(self, log: Log, line: str) -> None:
        role = line.removeprefix("/serial/")
        self.at = [
            (n, t)
            for n, t, m in log.ordered("/events")
            if event_category(m)[0] == f"serial_error/{role}"
        ]
        self.window_s = error_window_s(log) if self.at else 0.0

    def recent(self, before: int, t_s: float) -> bool:
        """A failure reported before the ``before``-th message, within the window of ``t_s``."""
        return any(n < before and t_s - t <= self.window_s for n, t in self.at)


def error_window_s(log: Log) -> float:
    """How long after a reported line error the passive decode may pair nothing: the drive's
    frame timeout and two periods (``_LineErrors``). LogError if the log lacks either."""
    frame_timeout_ms = log.run.need_config("drives", "frame_timeout_ms", (int, float))
    return frame_timeout_ms / 1e3 + 2 / log.run.need("rate_hz")


def drive_roles(log: Log) -> list[str]:
    """The drive lines whose raw traffic the log holds."""
    return sorted(
        {t.split("/")[2] for t in log.raw if t.startswith("/serial/")} & {"left", "right", "drives"}
    )


SideCheck = tuple[str | None, Mismatch | None]  # a drive side's line of the report, or why not


def line_checks(log: Log, role: str) -> dict[str, SideCheck]:
    """``check_side`` of each drive side decoded on the line ``role`` (``line_traffic``)."""
    return {side: check_side(log, side, found) for side, found in line_traffic(log, role).items()}


def check_side(log: Log, side: str, decoded: _DriveTraffic) -> SideCheck:
    """The side's /drive/<side>/command and /state against the values ``decoded`` on its line.

    Shortly after a transaction the loop reported as failed (a serial_error event), the
    passive decode may find no frame it can pair (``_LineErrors``): such a message, with
    nothing decoded, is counted as unverifiable instead of failing; a decoded value that
    differs always fails.
    """
    errors = _LineErrors(log, decoded.line)
    checked = unverifiable = 0
    for topic, fields in (
        (
            f"/drive/{side}/command",
            {"current_mA": decoded.command, "controlword": decoded.controlword},
        ),
        (
            f"/drive/{side}/state",
            {
                "velocity_rpm": decoded.velocity,
                "statusword": decoded.statusword,
                "current_mA": decoded.current,
            },
        ),
    ):
        cursors = {name: _Cursor(values) for name, values in fields.items()}
        for n, t, m in log.ordered(topic):
            for name, cursor in cursors.items():
                value, logged = cursor.take(n), m.get(name)
                if logged is None:
                    continue  # not read this cycle
                if value is None and errors.recent(n, t):
                    unverifiable += 1
                elif value != logged:
                    what = f"{name} vs {decoded.line or 'the line'}"
                    return None, Mismatch(topic, t, what, logged, value, "decoded")
                else:
                    checked += 1
    if not (checked or unverifiable):
        return None, None
    note = f"; {unverifiable} beside reported line errors undecodable" if unverifiable else ""
    return (
        f"/drive/{side}: {checked} setpoints, velocities and statuswords equal to the "
        f"EPOS frames decoded from {decoded.line or 'no line'}{note}"
    ), None


def verify_drives(
    log: Log, per_line: list[dict[str, SideCheck]] | None = None
) -> tuple[list[str], Mismatch | None]:
    """Each setpoint and read-back against the EPOS traffic on its line: ``line_checks`` of
    each of ``drive_roles``, run here unless given. A side found on two lines (a gateway
    beside a line of its own) is checked against both lines' values together."""
    roles = drive_roles(log)
    if per_line is None:
        per_line = [line_checks(log, role) for role in roles]
    if not roles:
        return [], None
    lines = []
    for side in ("left", "right"):
        found = [checks[side] for checks in per_line if side in checks]
        if len(found) == 1:
            line, mismatch = found[0]
        elif not found:  # no line carries it: its messages, if any, have nothing to match
            line, mismatch = check_side(log, side, _DriveTraffic())
        else:
            merged = _DriveTraffic()
            for role in roles:
                decoded = line_traffic(log, role).get(side)
                if decoded is not None:
                    merged.line = merged.line or decoded.line
                    for name in ("command", "controlword", "velocity", "statusword", "current"):
                        getattr(merged, name).update(getattr(decoded, name))
            line, mismatch = check_side(log, side, merged)
        if mismatch is not None:
            return [], mismatch
        if line is not None:
            lines.append(line)
    return lines, None


@collector_paused()
def verify(log: Log) -> Verification:
    """Every check --verify runs; the first mismatch in the order IMU, drives, controller.

    The IMU's check, each drive line's and the controller's run on as many cores as there
    are (``forked``): they share only the log, and a 60 s run's log is ~10^5 frames.
    """
    roles = drive_roles(log)
    raw = log.raw

    def size(*topics: str) -> int:
        return sum(len(raw.get(topic, ())) for topic in topics)

    controller = logged_controller(log)  # here: a refusal comes before any work
    for role in roles:  # and what the drive checks read from the run metadata
        _drive_sides(log, role)
    line_errors = {f"serial_error/{role}" for role in roles}
    if any(event_category(m)[0] in line_errors for _, m in log.messages("/events")):
        error_window_s(log)
    jobs: list[Callable[[], Any]] = [
        lambda: verify_imu(log),
        lambda: verify_controller(log, controller),
    ]
    costs = [size("/serial/imu/rx", "/imu"), size("/control")]
    for role in roles:
        jobs.append(lambda role=role: line_checks(log, role))
        costs.append(2 * size(f"/serial/{role}/rx", f"/serial/{role}/tx"))
    imu, controller, *per_line = forked.run_jobs(jobs, costs)
    result = Verification()
    for check in (
        imu.get,
        lambda: verify_drives(log, [checks.get() for checks in per_line]),
        controller.get,
    ):
        lines, mismatch = check()
        result.checks.extend(lines)
        if mismatch is not None:
            result.mismatch = mismatch
            break
    return result
