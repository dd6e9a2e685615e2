"""The messages the loop and the simulation both write, and their JSON encoding.

One builder per message kind, so a field misspelt is an error here, not a column missing
from the log. The encoding is orjson's where it is installed (a dependency on CPython): on
these messages 10 to 20 times the standard library's speed, the same JSON text but for how
a float is spelt (each reads back to the same bits). The standard library's encoding
stands in where orjson is missing, or refuses a value it has no rule for.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable
from functools import partial
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from protocols import gx1

try:
    import orjson
except ImportError:  # not on every platform: the standard library's encoding is used
    orjson = None


def _numpy_scalar(value: Any) -> Any:
    if hasattr(value, "item"):  # numpy scalars and 0-d arrays
        return value.item()
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"cannot log a {type(value).__name__}")


_encode_strict = json.JSONEncoder(
    separators=(",", ":"), allow_nan=False, default=_numpy_scalar
).encode


def _finite_or_null(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_null(v) for v in value]
    return _finite_or_null(_numpy_scalar(value)) if hasattr(value, "item") else value


# -- the messages the loop and the simulation both write: one builder each, so a field
#    misspelt is an error here, not a column missing from the log


def control_message(
    *,
    theta_rad: float,
    theta_dot_rad_s: float,
    phi_dot_rad_s: float,
    phi_dot_ref_rad_s: float,
    tau_asked_Nm: float,
    tau_sent_Nm: float,
    controller: str,
    terms: dict[str, float],
) -> dict[str, Any]:
    """/control: the controller's inputs, terms, and the torque asked and sent."""
    return {
        "theta_rad": theta_rad,
        "theta_dot_rad_s": theta_dot_rad_s,
        "phi_dot_rad_s": phi_dot_rad_s,
        "phi_dot_ref_rad_s": phi_dot_ref_rad_s,
        "tau_asked_Nm": tau_asked_Nm,
        "tau_sent_Nm": tau_sent_Nm,
        "controller": controller,
        "terms": terms,
    }


def loop_message(
    *,
    cycle: int,
    period_us: float,
    compute_us: float,
    io_us: float,
    overrun: bool,
    missed: int,
    wake_late_us: float,
    cpu_us: float,
    gc_in_cycle: int,
) -> dict[str, Any]:
    """/loop: one cycle's timing."""
    return {
        "cycle": cycle,
        "period_us": period_us,
        "compute_us": compute_us,
        "io_us": io_us,
        "overrun": overrun,
        "missed": missed,
        "wake_late_us": wake_late_us,
        "cpu_us": cpu_us,
        "gc_in_cycle": gc_in_cycle,
    }


def truth_message(
    *,
    phi_rad: float,
    theta_rad: float,
    phi_dot_rad_s: float,
    theta_dot_rad_s: float,
    tau_Nm: float,
    tau_push_Nm: float,
) -> dict[str, Any]:
    """/plant/truth: the emulated or simulated plant's exact state and torques."""
    return {
        "phi_rad": phi_rad,
        "theta_rad": theta_rad,
        "phi_dot_rad_s": phi_dot_rad_s,
        "theta_dot_rad_s": theta_dot_rad_s,
        "tau_Nm": tau_Nm,
        "tau_push_Nm": tau_push_Nm,
    }


EVENT_CATEGORIES = frozenset({"fault", "state", "warning", "push", "serial_error", "drive_end"})
ROLE_CATEGORIES = frozenset({"serial_error", "drive_end"})  # CATEGORY/<role>, named by the role
EVENT_SOURCE = "twip-hil"


def event_message(
    *, ns: int, level: int, category: str, text: str, file: str, line: int
) -> dict[str, Any]:
    """/events, a foxglove.Log: ``name`` is who logged it (Foxglove's node name), twip-hil or,
    for ``serial_error/<role>`` and ``drive_end/<role>``, the role; the message is
    ``CATEGORY: text``."""
    kind, _, role = category.partition("/")
    return {
        "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
        "level": level,
        "message": f"{kind}: {text}",
        "name": role or EVENT_SOURCE,
        "file": file,
        "line": line,
    }


def event_category(message: dict[str, Any]) -> tuple[str, str]:
    """(category, text) of an /events message, as ``Recorder.event`` was given them; a log
    written before the category moved into the message had it as the name."""
    name, text = str(message.get("name", "")), str(message.get("message", ""))
    kind, sep, rest = text.partition(": ")
    if not sep or kind not in EVENT_CATEGORIES:
        return name, text
    return (f"{kind}/{name}" if kind in ROLE_CATEGORIES else kind), rest


# -- how the run's shutdown left each drive: an /events message of category DRIVE_END + role,
#    in words for a reader, with the state first and the setpoint in mA, for the summary

DRIVE_END = "drive_end/"
DRIVE_STATES = ("disabled", "unreachable")
_SETPOINT = re.compile(r"setpoint (-?\d+) mA")


def drive_end_message(
    *,
    disabled: bool,
    setpoint_mA: int | None,
    zeroed: bool,
    statusword: int | None,
    problem: str | None,
) -> str:
    """The /events message of one drive's end, e.g. "disabled: setpoint 0 mA, statusword
    0x0121" or "unreachable: last acknowledged setpoint 9 mA, no statusword (right: line
    lost ...)"."""
    state = DRIVE_STATES[0] if disabled else DRIVE_STATES[1]
    if setpoint_mA is None:
        setpoint = "setpoint unknown"
    else:
        setpoint = f"{'' if zeroed else 'last acknowledged '}setpoint {setpoint_mA} mA"
    status = "no statusword" if statusword is None else f"statusword 0x{statusword:04X}"
    detail = f" ({problem})" if problem and not disabled else ""
    return f"{state}: {setpoint}, {status}{detail}"


def read_drive_end(message: str) -> dict[str, Any]:
    """``{"state", "setpoint_mA"}`` from a ``drive_end_message`` (setpoint None if unknown)."""
    state = message.partition(":")[0].strip()
    found = _SETPOINT.search(message)
    return {
        "state": state if state in DRIVE_STATES else DRIVE_STATES[1],
        "setpoint_mA": int(found.group(1)) if found else None,
    }


def stdlib_encode(message: dict[str, Any]) -> bytes:
    """Compact JSON by the standard library; a NaN or infinity (not valid JSON) as null."""
    try:
        return _encode_strict(message).encode()
    except ValueError:
        return _encode_strict(_finite_or_null(message)).encode()


def orjson_encode(message: dict[str, Any]) -> bytes:
    """``stdlib_encode``'s JSON by orjson (NaN and infinity are null there too); what orjson
    refuses (an integer beyond 64 bits, a key that is no string, a value ``_numpy_scalar``
    cannot turn into a number) goes to ``stdlib_encode``, which says what it cannot log."""
    try:
        return orjson.dumps(message, default=_numpy_scalar)
    except TypeError:  # orjson.JSONEncodeError is one
        return stdlib_encode(message)


def stdlib_encode_all(messages: Iterable[dict[str, Any]]) -> list[bytes]:
    """``stdlib_encode`` of each message."""
    return list(map(stdlib_encode, messages))


def orjson_encode_all(messages: Iterable[dict[str, Any]]) -> list[bytes]:
    """``orjson_encode`` of each message: orjson mapped over them all (no Python step a
    message), or, if it refuses one, each through ``orjson_encode``."""
    messages = list(messages)
    try:
        return list(map(_orjson_dumps, messages))
    except TypeError:
        return list(map(orjson_encode, messages))


def stdlib_int_array(values: list[int] | tuple[int, ...]) -> bytes:
    """A JSON array of integers, built by hand: they need no escaping."""
    return b"[%b]" % ",".join(map(str, values)).encode()


encode_message = stdlib_encode if orjson is None else orjson_encode
encode_messages = stdlib_encode_all if orjson is None else orjson_encode_all
int_array = stdlib_int_array if orjson is None else orjson.dumps  # integers of 64 bits
_orjson_dumps = None if orjson is None else partial(orjson.dumps, default=_numpy_scalar)


def imu_message(s: gx1.EulerAccelRate) -> dict[str, Any]:
    """/imu: one sample, SI units, with the device timer ticks; as the host logs it and as
    ``replay --verify`` rebuilds it from the logged bytes."""
    return {
        "roll_rad": s.roll_rad,
        "pitch_rad": s.pitch_rad,
        "yaw_rad": s.yaw_rad,
        "accel_mps2": list(s.accel_mps2),
        "rate_rad_s": list(s.rate_rad_s),
        "timer_ticks": s.timer_ticks,
    }
