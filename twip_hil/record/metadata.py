"""The run's metadata record (``twip-hil.run``): one writer, one reader.

``run`` and ``sim`` describe their run as a ``RunMetadata``; the recorder adds the clock, the
versions and the time anchors (``stamped``) and writes ``to_record()``. Every value in the
file is a string: text as it is, structured values as JSON, the rate and the clock anchor as
``repr`` of a float (read back bit for bit), the wall anchor's nanoseconds in decimal.

Summary, replay, verify and the Python API read it with ``from_log`` / ``from_record``, so a
value is parsed once, the same way everywhere, and a value that does not parse is a LogError
naming it. Any field may be absent from a file (a log from before the field existed, a
test's few): a reader that needs one asks ``need``, which says which field the log lacks
instead of putting a default in its place.
"""

from __future__ import annotations

import dataclasses
import json
import math
import platform
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from twip_hil import __version__
from twip_hil.control.controller import HInfWeights
from twip_hil.control.model import TwipParams
from twip_hil.record.logerrors import LogError

if TYPE_CHECKING:
    from twip_hil.control.loading import ControllerSource
    from twip_hil.record.logread import Log

RUN_METADATA = "twip-hil.run"


def _json(kind: type) -> dict[str, Any]:
    return {"write": json.dumps, "read": json.loads, "kind": kind}


def _float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text!r} is not a finite number")
    return value


def _rate_hz(text: str) -> float:
    value = _float(text)
    if value <= 0:
        raise ValueError(f"{text!r} is not a positive rate")
    return value


_TEXT = {"write": str, "read": str, "kind": str}
_FLOAT = {"write": lambda v: repr(float(v)), "read": _float, "kind": float}
_RATE = {**_FLOAT, "read": _rate_hz}
_INT = {"write": str, "read": int, "kind": int}


@dataclass(frozen=True)
class RunMetadata:
    """What a log says about its run; None where the file does not say (see module doc).

    Field order is the record's key order."""

    controller: str | None = field(default=None, metadata=_TEXT)  # the SPEC it was loaded by
    controller_options: dict[str, Any] | None = field(default=None, metadata=_json(dict))
    controller_source: dict[str, Any] | None = field(default=None, metadata=_json(dict))
    command_line: str | None = field(default=None, metadata=_TEXT)
    config: dict[str, Any] | None = field(default=None, metadata=_json(dict))  # sim: {"sim": ..}
    params: dict[str, float] | None = field(default=None, metadata=_json(dict))  # TwipParams
    weights: dict[str, float] | None = field(default=None, metadata=_json(dict))  # HInfWeights
    rate_hz: float | None = field(default=None, metadata=_RATE)  # the configured rate
    emulated: bool | None = field(default=None, metadata=_json(bool))
    dry_run: bool | None = field(default=None, metadata=_json(bool))
    emulated_robot: dict[str, Any] | None = field(default=None, metadata=_json(dict))
    ports: dict[str, str] | None = field(default=None, metadata=_json(dict))  # role -> device
    clock: str | None = field(default=None, metadata=_TEXT)  # "real" or "sim"
    versions: dict[str, str] | None = field(default=None, metadata=_json(dict))
    anchor_wall_ns: int | None = field(default=None, metadata=_INT)
    anchor_clock_s: float | None = field(default=None, metadata=_FLOAT)
    extra: dict[str, str] = field(default_factory=dict)  # keys this version does not know
    source: str = field(default="", compare=False, repr=False)  # the log's name, for errors

    @classmethod
    def for_controller(
        cls, source: ControllerSource, options: Mapping[str, Any], **fields: Any
    ) -> RunMetadata:
        """A run of the controller loaded from ``source`` with ``options``, and ``fields``."""
        return cls(
            controller=source.spec,
            controller_options=dict(options),
            controller_source=source.to_dict(),
            **fields,
        )

    def stamped(
        self, *, simulated: bool, anchor_wall_ns: int, anchor_clock_s: float
    ) -> RunMetadata:
        """As the recorder writes it: with the time anchors, and the clock and the versions
        unless given."""
        return dataclasses.replace(
            self,
            clock=self.clock or ("sim" if simulated else "real"),
            versions=self.versions or default_versions(),
            anchor_wall_ns=anchor_wall_ns,
            anchor_clock_s=anchor_clock_s,
        )

    def to_record(self) -> dict[str, str]:
        """The ``twip-hil.run`` record: the fields given, in order, then ``extra``."""
        record = {}
        for spec in _RECORDED:
            value = getattr(self, spec.name)
            if value is not None:
                write: Callable[[Any], str] = spec.metadata["write"]
                record[spec.name] = write(value)
        return record | self.extra

    def as_dict(self) -> dict[str, Any]:
        """The fields the log holds, as read, then ``extra``: the Python API's view."""
        given = {spec.name: getattr(self, spec.name) for spec in _RECORDED}
        return {k: v for k, v in given.items() if v is not None} | self.extra

    @classmethod
    def from_record(cls, record: Mapping[str, str], source: str = "") -> RunMetadata:
        """The fields of a ``twip-hil.run`` record; LogError naming a value that does not
        parse as its field's kind."""
        values: dict[str, Any] = {}
        for spec in _RECORDED:
            text = record.get(spec.name)
            if text is None:
                continue
            kind: type = spec.metadata["kind"]
            try:
                value = spec.metadata["read"](text)
                if type(value) is not kind:
                    raise ValueError(f"a {type(value).__name__}, not a {kind.__name__}")
            except (ValueError, TypeError, RecursionError) as error:
                raise LogError(
                    f"{source}: the run metadata's {spec.name} is unusable: {error}"
                ) from None
            values[spec.name] = value
        extra = {k: v for k, v in record.items() if k not in _NAMES}
        return cls(**values, extra=extra, source=source)

    @classmethod
    def from_log(cls, log: Log) -> RunMetadata:
        """The run metadata of a log read by ``logread`` (every field None if it has none)."""
        return cls.from_record(log.metadata.get(RUN_METADATA, {}), log.path.name)

    def need(self, name: str) -> Any:
        """The field ``name``; LogError saying the log lacks it."""
        value = getattr(self, name)
        if value is None:
            raise LogError(f"{self.source}: the run metadata has no {name}")
        return value

    def config_value(self, section: str, key: str) -> Any:
        """``config[section][key]``, None where the log does not record it."""
        table = (self.config or {}).get(section)
        return table.get(key) if isinstance(table, dict) else None

    def need_config(self, section: str, key: str, kind: type | tuple[type, ...]) -> Any:
        """``config_value``; LogError naming ``config.SECTION.KEY`` where it is not there or
        not of ``kind``."""
        value = self.config_value(section, key)
        if value is None:
            raise LogError(f"{self.source}: the run metadata has no config.{section}.{key}")
        if not isinstance(value, kind) or isinstance(value, bool):
            raise LogError(
                f"{self.source}: the run metadata's config.{section}.{key} is unusable: {value!r}"
            )
        return value

    def twip_params(self) -> TwipParams:
        """The run's TwipParams; LogError if the log has none or they do not fit."""
        return self._built("params", TwipParams)

    def hinf_weights(self) -> HInfWeights:
        """The run's HInfWeights; LogError if the log has none or they do not fit."""
        return self._built("weights", HInfWeights)

    def _built(self, name: str, cls: Callable[..., Any]) -> Any:
        try:
            return cls(**self.need(name))
        except (TypeError, ValueError) as error:
            raise LogError(
                f"{self.source}: the run metadata's {name} are unusable: {error}"
            ) from None


_RECORDED = tuple(f for f in dataclasses.fields(RunMetadata) if "write" in f.metadata)
_NAMES = frozenset(f.name for f in _RECORDED)


def default_versions() -> dict[str, str]:
    """twip-hil's, Python's and the installed versions of what the log depends on."""
    from importlib.metadata import PackageNotFoundError, version

    found = {"twip-hil": __version__, "python": platform.python_version()}
    for package in ("mcap", "numpy", "pyserial", "zstandard"):
        try:
            found[package] = version(package)
        except PackageNotFoundError:
            continue
    return found
