"""The effective configuration of a run: defaults, overlaid by a TOML file, then the command line.

Every key is validated against the dataclass that holds it, so a typo in a config file is an
error naming the file, the section and the key, never a silently ignored setting.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from twip_hil.control.controller import HInfWeights
from twip_hil.control.model import TwipParams

EPOS_BAUDS = (9600, 14400, 19200, 38400, 57600, 115200)
GX1_BAUDS = (9600, 19200, 38400, 57600, 115200)
MAX_TIMEOUT_S = 10.0  # any wait on a device: longer is a hang, and select() overflows
MAX_RATE_HZ = 10_000.0  # a hundred times what the wires allow; above it deadlines vanish


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names where it came from."""


@dataclass(frozen=True)
class LoopConfig:
    """The fixed-rate loop and its safety limits."""

    rate_hz: float = 100.0
    duration_s: float | None = None
    controller: Literal["hinf", "lqr"] = "hinf"
    phi_dot_ref_rad_s: float = 0.0
    tilt_limit_deg: float = 100.0
    tilt_grace_s: float = 0.5
    stale_periods: float = 3.0
    realtime: bool = False  # ask for SCHED_FIFO, mlockall and a CPU of its own for the loop

    def validate(self) -> None:
        _positive("loop", "rate_hz", self.rate_hz)
        if self.rate_hz > MAX_RATE_HZ:
            raise ConfigError(
                f"[loop] rate_hz must be at most {MAX_RATE_HZ:g}, got {self.rate_hz!r}"
            )
        if self.duration_s is not None:
            _positive("loop", "duration_s", self.duration_s)
        _positive("loop", "tilt_limit_deg", self.tilt_limit_deg)
        _non_negative("loop", "tilt_grace_s", self.tilt_grace_s)
        _positive("loop", "stale_periods", self.stale_periods)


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
        _choice("imu", "baud", self.baud, GX1_BAUDS)
        _choice("imu", "sign", self.sign, (1, -1))
        _timeout("imu", "timeout_s", self.timeout_s)


@dataclass(frozen=True)
class DrivesConfig:
    """The two EPOS lines (or one gateway line reaching both by node id).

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
    left_node: int = 1
    right_node: int = 2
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
        _choice("drives", "baud", self.baud, EPOS_BAUDS)
        for key in ("left_node", "right_node"):
            _choice("drives", key, getattr(self, key), range(128))
        for key in ("left_polarity", "right_polarity"):
            _choice("drives", key, getattr(self, key), (1, -1))
        _choice("drives", "retries", self.retries, range(11))
        _timeout("drives", "timeout_s", self.timeout_s)
        _timeout("drives", "cycle_timeout_s", self.cycle_timeout_s)
        _timeout("drives", "shutdown_timeout_s", self.shutdown_timeout_s, low_s=0.1)
        _choice("drives", "frame_timeout_ms", self.frame_timeout_ms, range(1, 0x10000))
        if self.frame_timeout_ms / 1000.0 >= self.cycle_timeout_s:
            raise ConfigError(
                "[drives] frame_timeout_ms must be shorter than cycle_timeout_s, so that a "
                "drive has dropped a broken frame before the host retries"
            )
        _positive("drives", "status_every", self.status_every)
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

    @property
    def emulated(self) -> bool:
        """No device port given at all: the run talks to the emulated robot."""
        d = self.drives
        return not (self.imu.port or d.left_port or d.right_port or d.gateway_port)

    def validate(self) -> None:
        self.loop.validate()
        self.imu.validate()
        self.drives.validate()
        for f in dataclasses.fields(self.params):
            value = getattr(self.params, f.name)
            if not (value >= 0 if f.name == "k" else value > 0):
                raise ConfigError(f"[params] {f.name} must be positive, got {value!r}")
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
        return {s.name: dataclasses.asdict(getattr(self, s.name)) for s in dataclasses.fields(self)}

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
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)


def load(path: Path | None = None, overrides: dict[str, dict[str, Any]] | None = None) -> RunConfig:
    """Defaults, then the TOML file at ``path``, then ``overrides`` (section -> key -> value)."""
    sections: dict[str, dict[str, Any]] = {}
    origin = "defaults"
    if path is not None:
        origin = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read config file ({exc.strerror})") from None
        try:
            sections = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    config = _build(RunConfig(), sections, origin)
    if overrides:
        config = _build(config, overrides, "command line")
    try:
        config.validate()
    except ConfigError as exc:
        raise ConfigError(f"{origin}: {exc}") from None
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


def _positive(section: str, key: str, value: float) -> None:
    if not value > 0:
        raise ConfigError(f"[{section}] {key} must be positive, got {value!r}")


def _timeout(section: str, key: str, value: float, low_s: float = 0.0) -> None:
    """A wait on a device: positive (at least ``low_s``) and at most MAX_TIMEOUT_S."""
    if not (value > 0 and low_s <= value <= MAX_TIMEOUT_S):
        span = (
            f"{low_s:g} to {MAX_TIMEOUT_S:g} s"
            if low_s
            else f"positive, at most {MAX_TIMEOUT_S:g} s"
        )
        raise ConfigError(f"[{section}] {key} must be {span}, got {value!r}")


def _non_negative(section: str, key: str, value: float) -> None:
    if not value >= 0:
        raise ConfigError(f"[{section}] {key} must not be negative, got {value!r}")


def _choice(section: str, key: str, value: Any, allowed: Any) -> None:
    if value not in allowed:
        shown = f"{allowed.start}..{allowed.stop - 1}" if isinstance(allowed, range) else allowed
        raise ConfigError(f"[{section}] {key} must be one of {shown}, got {value!r}")
