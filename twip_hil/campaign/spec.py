"""A campaign's definition: axes, fixed values, duration, boundary; and the samples it spans.

An axis is ``NAME=START:STOP:STEP`` (STOP included when the steps land on it) or
``NAME=V1,V2,...``. The axes form a grid, in the order given; with ``random`` the samples are
instead a seeded Latin hypercube: each range axis cut into ``random`` equal strata, one draw
in each, and each list axis's values dealt out evenly, all shuffled independently.

A spec file (TOML) holds the same, the command line adding to it and overriding it::

    duration = 10.0
    boundary = "theta0_deg"
    [set]
    rate_hz = 100
    [axes]
    motor_torque_limit_Nm = [2, 4]
    err_m = "-0.2:0.2:0.1"
    [random]
    n = 200
    seed = 1
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from twip_hil import files
from twip_hil.campaign import inputs
from twip_hil.errors import UsageError

BOUNDARIES: dict[str, tuple[float, float, float]] = {
    "theta0_deg": (0.0, inputs.TILT_LIMIT_DEG, 0.1),
    "push_Nm": (0.0, 50.0, 0.1),
}
"""Boundary inputs: (low, high, tolerance). The search assumes the low end recovers and the
high end does not (theta0 at the tilt limit is on the ground by definition)."""

MAX_SAMPLES = 1_000_000
"""The most samples an axis, the grid or --random may give: a million runs of 10 s take hours
on a workstation's cores; beyond that a mistyped STEP, not a campaign, is the likely cause."""
MAX_SEED = 2**63 - 1  # the Parquet column is int64; numpy takes seeds >= 0


class SpecError(UsageError):
    """The campaign cannot be run as given: one line for the user."""


@dataclass(frozen=True)
class Axis:
    name: str
    values: tuple[Any, ...]
    span: tuple[float, float] | None = None  # a range axis: (START, STOP), for random draws


@dataclass
class SweepSpec:
    axes: list[Axis] = field(default_factory=list)
    fixed: dict[str, Any] = field(default_factory=dict)
    duration_s: float = inputs.DEFAULT_DURATION_S
    random: int | None = None
    seed: int = 0
    boundary: str | None = None

    def base(self) -> dict[str, Any]:
        """A sample's values before the axes: defaults, then the fixed ones."""
        return {**inputs.defaults(), **self.fixed, "duration_s": self.duration_s, "seed": self.seed}

    def count(self) -> int:
        """How many samples (with a boundary: points) ``points`` gives, without making them."""
        if self.random is not None:
            return self.random if self.axes else 1
        return math.prod(len(axis.values) for axis in self.axes)

    def points(self) -> list[dict[str, Any]]:
        """Every sample (or, with a boundary, every point of the other axes), validated."""
        base = self.base()
        if not self.axes:
            samples = [dict(base)]
        elif self.random is not None:
            samples = [
                {**base, **drawn} for drawn in latin_hypercube(self.axes, self.random, self.seed)
            ]
        else:
            names = [axis.name for axis in self.axes]
            samples = [
                {**base, **dict(zip(names, values, strict=True))}
                for values in itertools.product(*(axis.values for axis in self.axes))
            ]
        for sample in samples:
            try:
                inputs.validate(sample)
            except ValueError as exc:
                varying = {a.name: sample[a.name] for a in self.axes}
                where = f" at {varying}" if varying else ""
                raise SpecError(f"{exc}{where}") from None
        return samples


def parse_axis(text: str) -> Axis:
    """``NAME=START:STOP:STEP`` or ``NAME=V1,V2,...``; SpecError for a bad one."""
    name, sep, values = text.partition("=")
    name = name.strip()
    if not sep or not values.strip():
        raise SpecError(f"--axis {text!r}: expected NAME=START:STOP:STEP or NAME=V1,V2,...")
    try:
        if ":" in values and inputs.input_named(name).kind is float:
            return _range_axis(name, values)
        listed = values.split(",")
        _check_size(len(listed))
        return Axis(name, tuple(inputs.parse_value(name, v) for v in listed))
    except ValueError as exc:
        raise SpecError(f"--axis {text!r}: {exc}") from None


def _range_axis(name: str, text: str) -> Axis:
    parts = text.split(":")
    if len(parts) != 3:
        raise UsageError("a range is START:STOP:STEP")
    try:
        start, stop, step = (float(p) for p in parts)
    except ValueError:
        raise UsageError("START, STOP and STEP must be numbers") from None
    if not all(math.isfinite(v) for v in (start, stop, step)) or step <= 0 or stop < start:
        raise UsageError("empty range: it needs START <= STOP and STEP > 0")
    count = math.floor((stop - start) / step + 1e-9) + 1
    _check_size(count)
    values = tuple(inputs.checked(name, round(start + i * step, 12)) for i in range(count))
    inputs.checked(name, stop)
    return Axis(name, values, (start, stop))


def _check_size(count: int) -> None:
    """Before an axis's values are made: ValueError if there would be too many."""
    if count > MAX_SAMPLES:
        raise UsageError(f"{count:,} values, more than the {MAX_SAMPLES:,} an axis may have")


def parse_setting(text: str) -> tuple[str, Any]:
    """``NAME=VALUE`` for --set; SpecError for a bad one."""
    name, sep, value = text.partition("=")
    if not sep:
        raise SpecError(f"--set {text!r}: expected NAME=VALUE")
    try:
        return name.strip(), inputs.parse_value(name.strip(), value)
    except ValueError as exc:
        raise SpecError(f"--set {text!r}: {exc}") from None


def load_spec(path: Path) -> SweepSpec:
    """A spec file (see the module); SpecError for an unreadable or bad one."""
    try:
        data = files.read_toml(path)
    except files.FileError as exc:
        raise SpecError(str(exc)) from None
    unknown = set(data) - {"duration", "boundary", "set", "axes", "random"}
    if unknown:
        raise SpecError(f"{path}: unknown keys {', '.join(sorted(unknown))}")
    spec = SweepSpec()
    for name, value in data.get("set", {}).items():
        spec.fixed[name] = _spec_value(path, name, value)
    for name, value in data.get("axes", {}).items():
        if isinstance(value, list):
            text = ",".join(str(v).lower() if isinstance(v, bool) else str(v) for v in value)
        else:
            text = str(value)
        spec.axes.append(parse_axis(f"{name}={text}"))
    if "duration" in data:
        spec.duration_s = _number(path, "duration", data["duration"])
    spec.boundary = data.get("boundary")
    random = data.get("random", {})
    if "n" in random:
        spec.random = int(_number(path, "random.n", random["n"]))
    spec.seed = int(_number(path, "random.seed", random.get("seed", 0)))
    return spec


def _spec_value(path: Path, name: str, value: Any) -> Any:
    try:
        return inputs.checked(name, value)
    except ValueError as exc:
        raise SpecError(f"{path}: [set] {exc}") from None


def _number(path: Path, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SpecError(f"{path}: {key} must be a number, got {value!r}")
    return float(value)


def check(spec: SweepSpec) -> None:
    """SpecError for what no sample can show: a bad duration, random count or boundary."""
    if not inputs.DURATION_S.contains(spec.duration_s):
        raise SpecError(f"duration must be {inputs.DURATION_S.describe()}, got {spec.duration_s!r}")
    if not 0 <= spec.seed <= MAX_SEED:
        raise SpecError(f"--seed must be within 0..2**63-1, got {spec.seed}")
    names = [axis.name for axis in spec.axes]
    twice = {n for n in names if names.count(n) > 1}
    if twice:
        raise SpecError(f"axis {', '.join(sorted(twice))} given twice")
    if spec.random is not None:
        if not 1 <= spec.random <= MAX_SAMPLES:
            raise SpecError(f"--random takes 1..{MAX_SAMPLES:,} samples, got {spec.random:,}")
        if not spec.axes:
            raise SpecError("--random draws over the axes: give at least one --axis")
    if spec.count() > MAX_SAMPLES:
        raise SpecError(
            f"the axes span {spec.count():,} samples, more than the {MAX_SAMPLES:,} a sweep may run"
        )
    if spec.boundary is not None:
        if spec.boundary not in BOUNDARIES:
            raise SpecError(
                f"unknown boundary {spec.boundary!r}: choose from {', '.join(BOUNDARIES)}"
            )
        if spec.boundary in names:
            raise SpecError(f"{spec.boundary} is the boundary searched: it cannot be an axis too")


def latin_hypercube(axes: list[Axis], n: int, seed: int) -> list[dict[str, Any]]:
    """``n`` samples of the axes (see the module), the same for the same seed."""
    rng = np.random.default_rng(seed)
    columns: dict[str, list[Any]] = {}
    for axis in axes:
        if axis.span is not None:
            low, high = axis.span
            strata = (rng.permutation(n) + rng.random(n)) / n
            columns[axis.name] = [float(low + (high - low) * u) for u in strata]
        else:
            dealt = [axis.values[i * len(axis.values) // n] for i in range(n)]
            columns[axis.name] = [dealt[i] for i in rng.permutation(n)]
    return [{name: values[i] for name, values in columns.items()} for i in range(n)]


def build(
    spec_file: Path | None,
    *,
    axes: list[str],
    settings: list[str],
    random: int | None,
    seed: int | None,
    duration_s: float | None,
    boundary: str | None,
) -> SweepSpec:
    """The spec file (if any) with the command line's options on top, checked."""
    spec = load_spec(spec_file) if spec_file is not None else SweepSpec()
    for text in settings:
        name, value = parse_setting(text)
        spec.fixed[name] = value
    given = [parse_axis(text) for text in axes]
    replaced = {axis.name for axis in given}
    spec.axes = [a for a in spec.axes if a.name not in replaced] + given
    if random is not None:
        spec.random = random
    if seed is not None:
        spec.seed = seed
    if duration_s is not None:
        spec.duration_s = duration_s
    if boundary is not None:
        spec.boundary = boundary
    check(spec)
    return spec
