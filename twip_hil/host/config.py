"""The effective configuration of a run: defaults, overlaid by a TOML file, then the command line.

Every key is validated against the dataclass that holds it, so a typo in a config file is an
error naming the file, the section and the key, never a silently ignored setting.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from twip_hil import files
from twip_hil.control.controller import HInfWeights
from twip_hil.control.model import GROUND_DEG, TwipParams
from twip_hil.errors import UsageError

EPOS_BAUDS = (9600, 14400, 19200, 38400, 57600, 115200)
GX1_BAUDS = (9600, 19200, 38400, 57600, 115200)
EPOS_PEAK_CURRENT_A = 10.0  # the EPOS 24/5's maximal output current
LEFT_NODE_ID, RIGHT_NODE_ID = 1, 2  # the robot's convention: the drives' ids behind a gateway


class ConfigError(UsageError):
    """A configuration value that cannot be used; the message names where it came from."""


@dataclass(frozen=True)
class Range:
    """The values a number may take: ``low <= x <= high`` (``low < x`` when not
    ``low_inclusive``). Every number of the configuration has one, so no value can overflow
    a timer, spin a loop forever or command the drives beyond what they deliver."""

    low: float
    high: float
    unit: str = ""
    low_inclusive: bool = True

    def contains(self, value: float) -> bool:
        above = value >= self.low if self.low_inclusive else value > self.low
        return above and value <= self.high

    def describe(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        if self.low == 0 and not self.low_inclusive:
            return f"positive, at most {self.high:g}{unit}"
        return f"within {self.low:g}..{self.high:g}{unit}"


def _positive_up_to(high: float, unit: str = "") -> Range:
    return Range(0.0, high, unit, low_inclusive=False)


RANGES: dict[str, dict[str, Range]] = {
    "loop": {
        "rate_hz": Range(1.0, 1000.0, "Hz"),
        "duration_s": _positive_up_to(1e6, "s"),
        "phi_dot_ref_rad_s": Range(-50.0, 50.0, "rad/s"),
        "tilt_limit_deg": _positive_up_to(GROUND_DEG, "deg"),  # beyond the ground: no fault
        "tilt_grace_s": Range(0.0, 60.0, "s"),
        "arm_below_deg": _positive_up_to(GROUND_DEG, "deg"),
        "arm_timeout_s": _positive_up_to(3600.0, "s"),
        "stale_periods": _positive_up_to(1000.0, "periods"),
    },
    "imu": {
        "offset_deg": Range(-180.0, 180.0, "deg"),
        "timeout_s": _positive_up_to(10.0, "s"),
    },
    "drives": {
        "left_node": Range(0, 127),
        "right_node": Range(0, 127),
        "retries": Range(0, 10),
        "timeout_s": _positive_up_to(10.0, "s"),
        "cycle_timeout_s": _positive_up_to(10.0, "s"),
        "shutdown_timeout_s": Range(0.1, 10.0, "s"),
        "frame_timeout_ms": Range(1, 0xFFFF, "ms"),
        "status_every": Range(1, 1000, "cycles"),
    },
    "params": {
        "m": _positive_up_to(1000.0, "kg"),
        "Mr": _positive_up_to(1000.0, "kg"),
        "l": _positive_up_to(10.0, "m"),
        "r": _positive_up_to(10.0, "m"),
        "Ip": _positive_up_to(1000.0, "kg m^2"),
        "Ir": _positive_up_to(1000.0, "kg m^2"),
        "k": Range(0.0, 100.0, "N m s/rad"),
        "g": _positive_up_to(100.0, "m/s^2"),
        "kt_Nm_A": _positive_up_to(10.0, "N m/A"),
        "gear": Range(1.0, 10000.0),
        "efficiency": Range(0.01, 1.0),
        "motor_torque_limit_Nm": _positive_up_to(100.0, "N m"),
    },
    "weights": {
        name: _positive_up_to(1e4) for name in ("w1s", "w1r", "w2r", "wus", "wur", "gamma")
    },
}
"""Every number of the configuration and its range (docs/configuration.md)."""

SIM_RANGES: dict[str, Range] = {
    "rate_hz": Range(1.0, 10_000.0, "Hz"),
    "duration_s": _positive_up_to(3600.0, "s"),
    "push_Nm": Range(-1000.0, 1000.0, "N m"),
}
"""The numbers of a simulated run that no configuration key holds, and their ranges: those
of ``twip-hil sim`` and of every sample of ``twip-hil sweep`` (no serial line bounds the rate,
and a run must end in minutes)."""


@dataclass(frozen=True)
class LoopConfig:
    """The fixed-rate loop and its safety limits.

    ``run`` enables the drives only once |theta| is at or below ``arm_below_deg``, and ends
    on a fault if that has not happened within ``arm_timeout_s``: a robot lying on the
    ground is never swung up by surprise. The paper's largest start is 76 deg.
    """

    rate_hz: float = 100.0
    duration_s: float | None = None
    controller: str = "hinf"  # a SPEC: hinf, lqr, a plug-in's name, module:ATTR, file.py:ATTR
    phi_dot_ref_rad_s: float = 0.0
    tilt_limit_deg: float = 90.0  # inside the ground contact (100 deg), above the 76 deg start
    tilt_grace_s: float = 0.5
    arm_below_deg: float = 80.0
    arm_timeout_s: float = 10.0
    stale_periods: float = 3.0
    realtime: bool = False  # ask for SCHED_FIFO, mlockall and a CPU of its own for the loop

    def validate(self) -> None:
        _check_ranges("loop", self)
        if self.arm_below_deg >= self.tilt_limit_deg:
            raise ConfigError(
                "[loop] arm_below_deg must be below tilt_limit_deg: a robot armed beyond the "
                "tilt limit would be driven into the tilt fault"
            )


@dataclass(frozen=True)
class ImuConfig:
    """The 3DM-GX1 line and how it is mounted: theta = sign x angle - offset.

    ``calc_cycle`` other than "keep" writes that calculation-cycle set to the EEPROM where it
    differs; the unit uses it from its next power-up.
    """

    port: str | None = None
    baud: int = 38400
    mode: Literal["stream", "poll"] = "stream"
    angle: Literal["roll", "pitch", "yaw"] = "pitch"
    rate_axis: Literal["x", "y", "z"] = "y"
    sign: int = 1
    offset_deg: float = 0.0
    timeout_s: float = 0.5
    calc_cycle: Literal["keep", "default", "10ms", "3ms"] = "keep"

    def validate(self) -> None:
        _check_ranges("imu", self)
        _choice("imu", "baud", self.baud, GX1_BAUDS)
        _choice("imu", "sign", self.sign, (1, -1))


@dataclass(frozen=True)
class DrivesConfig:
    """The two EPOS lines (or one gateway line reaching both by node id).

    On lines of their own each drive is addressed as node 0 (the drive on the port), and
    ``left_node``/``right_node`` only check the wiring: drives that hold them the other way
    round are refused, ids that cannot tell them apart (both at the factory default) pass.

    ``timeout_s`` bounds each handshake step while setting up (maxon's 500 ms);
    ``cycle_timeout_s`` bounds it inside the real-time loop, where waiting half a second on
    a silent drive would leave the other one driving a falling robot. ``shutdown_timeout_s``
    is how long each request of the final stop (the zero, the disable, the statusword read
    back) is retried, whatever the loop's timeouts. ``frame_timeout_ms`` is
    written to each line's EPOS (object 0x2005, restored at the end): a drive left mid-frame
    by a lost byte must forget it before the host, having given up, sends its next opcode.
    ``pipeline`` sends each request without waiting for the ready-ack (two handshake turns
    fewer per transaction); the emulated drives accept it, EPOS firmware may not.
    """

    left_port: str | None = None
    right_port: str | None = None
    gateway_port: str | None = None
    baud: int = 115200
    left_node: int = LEFT_NODE_ID
    right_node: int = RIGHT_NODE_ID
    left_polarity: int = 1
    right_polarity: int = -1
    retries: int = 2
    timeout_s: float = 0.5
    cycle_timeout_s: float = 0.1
    shutdown_timeout_s: float = 1.0
    frame_timeout_ms: int = 50
    status_every: int = 10
    pipeline: bool = False

    def validate(self) -> None:
        _check_ranges("drives", self)
        _choice("drives", "baud", self.baud, EPOS_BAUDS)
        for key in ("left_polarity", "right_polarity"):
            _choice("drives", key, getattr(self, key), (1, -1))
        if self.frame_timeout_ms / 1000.0 >= self.cycle_timeout_s:
            raise ConfigError(
                "[drives] frame_timeout_ms must be shorter than cycle_timeout_s, so that a "
                "drive has dropped a broken frame before the host retries"
            )
        if self.gateway_port and (self.left_port or self.right_port):
            raise ConfigError("drives: give either gateway_port or left_port/right_port, not both")
        if self.gateway_port and self.left_node == self.right_node:
            raise ConfigError("drives: behind a gateway, left_node and right_node must differ")


@dataclass(frozen=True)
class RunConfig:
    """Everything a run depends on; recorded in the log's metadata."""

    loop: LoopConfig = field(default_factory=LoopConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    drives: DrivesConfig = field(default_factory=DrivesConfig)
    params: TwipParams = field(default_factory=TwipParams)
    weights: HInfWeights = field(default_factory=HInfWeights)
    controller: dict[str, Any] = field(default_factory=dict)
    """The ``[controller]`` table: options of ``[loop] controller``, as TOML gives them
    (checked by the controller's own factory, which alone knows them)."""

    @property
    def emulated(self) -> bool:
        """No device port given at all: the run talks to the emulated robot."""
        d = self.drives
        return not (self.imu.port or d.left_port or d.right_port or d.gateway_port)

    def validate(self) -> None:
        self.loop.validate()
        self.imu.validate()
        self.drives.validate()
        _check_ranges("params", self.params)
        _check_ranges("weights", self.weights)
        peak_A = self.params.motor_torque_limit_Nm / self.params.wheel_torque_per_A
        if peak_A > EPOS_PEAK_CURRENT_A:
            raise ConfigError(
                f"[params] motor_torque_limit_Nm / (kt_Nm_A x gear x efficiency) asks "
                f"{peak_A:.4g} A of a drive, beyond the EPOS 24/5's {EPOS_PEAK_CURRENT_A:g} A"
            )
        d = self.drives
        if not self.emulated:
            missing = []
            if not self.imu.port:
                missing.append("imu")
            if not d.gateway_port:
                missing += [r for r, p in (("left", d.left_port), ("right", d.right_port)) if not p]
            if missing:
                raise ConfigError(
                    f"ports missing for {', '.join(missing)}: give --port ROLE=DEVICE for every "
                    "device (imu, left, right; or imu, drives for a gateway), or none at all "
                    "for the emulated robot"
                )

    def to_dict(self) -> dict[str, dict[str, Any]]:
        sections = {
            s.name: dataclasses.asdict(getattr(self, s.name))
            for s in dataclasses.fields(self)
            if s.name != "controller"
        }
        return {**sections, "controller": dict(self.controller)}

    def to_toml(self) -> str:
        """The effective configuration as TOML that ``load`` reads back (unset ports omitted)."""
        lines: list[str] = []
        for section, values in self.to_dict().items():
            lines.append(f"[{section}]")
            for key, value in values.items():
                if value is None:
                    lines.append(f"# {key} =  (unset)")
                else:
                    lines.append(f"{key} = {toml_value(value)}")
            lines.append("")
        return "\n".join(lines)


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return (
            "{" + ", ".join(f"{_toml_string(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
        )
    return repr(value)


def _toml_string(text: str) -> str:
    """A TOML basic string: quote and backslash escaped, control characters as \\uXXXX."""
    escaped = (
        "\\" + ch
        if ch in '"\\'
        else f"\\u{ord(ch):04x}"
        if ord(ch) < 0x20 or ord(ch) == 0x7F
        else ch
        for ch in text
    )
    return '"' + "".join(escaped) + '"'


def load(path: Path | None = None, overrides: dict[str, dict[str, Any]] | None = None) -> RunConfig:
    """Defaults, then the TOML file at ``path``, then ``overrides`` (section -> key -> value).

    A value out of its range is blamed on the layer that set it; a conflict between values
    on every layer given (the file, the command line)."""
    sections: dict[str, dict[str, Any]] = {}
    layers = []
    if path is not None:
        layers.append(str(path))
        try:
            sections = files.read_toml(Path(path))
        except files.FileError as exc:
            raise ConfigError(str(exc)) from None
    config = _build(RunConfig(), sections, str(path))
    if overrides and any(overrides.values()):
        layers.append("command line")
        config = _build(config, overrides, "command line")
    try:
        config.validate()
    except ConfigError as exc:
        raise ConfigError(f"{' + '.join(layers) or 'defaults'}: {exc}") from None
    return config


def _build(base: RunConfig, sections: dict[str, Any], origin: str) -> RunConfig:
    known = [f.name for f in dataclasses.fields(RunConfig)]
    replaced: dict[str, Any] = {}
    for name, values in sections.items():
        if name not in known:
            raise ConfigError(f"{origin}: unknown section [{name}] (known: {', '.join(known)})")
        if not isinstance(values, dict):
            raise ConfigError(f"{origin}: [{name}] must be a table of keys")
        current = getattr(base, name)
        if name == "controller":  # free-form: the command line's options over the file's
            replaced[name] = {**current, **values}
            continue
        hints = typing.get_type_hints(type(current))
        fields_ = {f.name for f in dataclasses.fields(current)}
        changes = {}
        for key, value in values.items():
            if key not in fields_:
                raise ConfigError(
                    f"{origin}: [{name}] unknown key {key!r} (known: {', '.join(sorted(fields_))})"
                )
            changes[key] = _coerce(f"{origin}: [{name}] {key}", hints[key], value)
            try:
                _check_range(name, key, changes[key])
            except ConfigError as exc:
                raise ConfigError(f"{origin}: {exc}") from None
        try:
            replaced[name] = dataclasses.replace(current, **changes)
        except ValueError as exc:
            raise ConfigError(f"{origin}: [{name}] {exc}") from None
    return dataclasses.replace(base, **replaced)


def _coerce(where: str, hint: Any, value: Any) -> Any:
    """Check ``value`` against a field's type hint; ints are accepted where floats are."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _coerce(where, inner, value)
    if origin is Literal:
        if value not in args:
            raise ConfigError(
                f"{where}: expected one of {', '.join(map(str, args))}, got {value!r}"
            )
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported setting type {hint!r}")


def _check_range(section: str, key: str, value: Any) -> None:
    allowed = RANGES.get(section, {}).get(key)
    if allowed is not None and value is not None and not allowed.contains(value):
        raise ConfigError(f"[{section}] {key} must be {allowed.describe()}, got {value!r}")


def _check_ranges(section: str, values: Any) -> None:
    for key in RANGES[section]:
        _check_range(section, key, getattr(values, key))


def _choice(section: str, key: str, value: Any, allowed: Any) -> None:
    if value not in allowed:
        shown = f"{allowed.start}..{allowed.stop - 1}" if isinstance(allowed, range) else allowed
        raise ConfigError(f"[{section}] {key} must be one of {shown}, got {value!r}")
