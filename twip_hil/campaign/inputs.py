"""What a sample is: every input of one simulated run, by name, with its default and its check.

A sample is a plain dict {name: value} holding every name of INPUTS plus ``duration_s`` and
``seed``: the same dict is a Parquet row's inputs, a resume key and what a worker runs. The
plant's errors are relative (``err_m = 0.1``: the real pendulum is 10 % heavier than the
controller's model, which stays at Table 1).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from twip_hil.control.controller import HInfWeights
from twip_hil.control.model import GROUND_DEG, TwipParams
from twip_hil.errors import UsageError
from twip_hil.host.config import RANGES, SIM_RANGES, Range

TILT_LIMIT_DEG = GROUND_DEG
"""Past this the pendulum is on the ground: the run ends as a fall, as in ``sim``."""

PLANT_ERRORS = {f"err_{name}": name for name in ("m", "Mr", "l", "r", "Ip", "Ir", "k")}
WEIGHTS = tuple(f.name for f in dataclasses.fields(HInfWeights))


@dataclass(frozen=True)
class Input:
    kind: type
    default: Any
    check: Callable[[Any], bool] = lambda value: True
    rule: str = ""


def _finite(value: float) -> bool:
    return math.isfinite(value)


def _at_least(low: float) -> Callable[[float], bool]:
    return lambda value: math.isfinite(value) and value >= low


def _above(low: float) -> Callable[[float], bool]:
    return lambda value: math.isfinite(value) and value > low


def _within(default: float, allowed: Range) -> Input:
    """An input whose range is the one ``sim`` or the configuration keeps for it."""
    return Input(float, default, allowed.contains, allowed.describe())


def _plant_error(param: str) -> Input:
    """A relative error whose perturbed parameter stays within the configuration's range."""
    nominal = getattr(_NOMINAL, param)
    allowed = RANGES["params"][param]
    return Input(
        float,
        0.0,
        lambda value: allowed.contains(nominal * (1.0 + value)),
        f"{param} = {nominal:g} x (1 + error) {allowed.describe()}",
    )


_NOMINAL = TwipParams()
_WEIGHTS = HInfWeights()

INPUTS: dict[str, Input] = {
    "controller": Input(
        str, "hinf", lambda v: bool(v.strip()), "hinf, lqr, or a SPEC as for run --controller"
    ),
    # initial state: deg, rad/s, rad/s
    "theta0_deg": Input(
        float,
        76.0,
        lambda v: math.isfinite(v) and abs(v) < TILT_LIMIT_DEG,
        f"within +-{TILT_LIMIT_DEG:g}",
    ),
    "theta_dot0": Input(float, 0.0, _finite, "finite"),
    "phi_dot0": Input(float, 0.0, _finite, "finite"),
    # actuation and timing: per motor N m, Hz, measurement delay ms, theta_dot noise std rad/s,
    # theta at the IMU's angle resolution
    "motor_torque_limit_Nm": _within(
        _NOMINAL.motor_torque_limit_Nm, RANGES["params"]["motor_torque_limit_Nm"]
    ),
    "rate_hz": _within(100.0, SIM_RANGES["rate_hz"]),
    "delay_ms": Input(float, 0.0, lambda v: 0.0 <= v <= 1000.0, "in [0, 1000]"),
    "gyro_noise": Input(float, 0.0, _at_least(0.0), ">= 0"),
    "quantize": Input(bool, False),
    **{name: _plant_error(param) for name, param in PLANT_ERRORS.items()},
    # one push tau_p: N m, start s, duration s; the wheel speed reference rad/s
    "push_Nm": _within(0.0, SIM_RANGES["push_Nm"]),
    "push_t_s": Input(float, 5.0, _at_least(0.0), ">= 0"),
    "push_s": Input(float, 0.2, _above(0.0), "> 0"),
    "phi_dot_ref": _within(0.0, RANGES["loop"]["phi_dot_ref_rad_s"]),
    **{name: _within(getattr(_WEIGHTS, name), RANGES["weights"][name]) for name in WEIGHTS},
}

DEFAULT_DURATION_S = 10.0
DURATION_S = SIM_RANGES["duration_s"]  # sim's: a sample is a sim run
RUN_KEYS = ("duration_s", "seed")
"""Besides the inputs, each sample carries the campaign's duration and noise seed."""


def parse_value(name: str, text: str) -> Any:
    """The value of input ``name`` written as ``text``; ValueError naming both if it is bad."""
    spec = input_named(name)
    if spec.kind is bool:
        lowered = text.strip().lower()
        if lowered in ("1", "true", "on", "yes"):
            return True
        if lowered in ("0", "false", "off", "no"):
            return False
        raise UsageError(f"{name}={text!r}: expected on or off")
    if spec.kind is str:
        value: Any = text.strip()
    else:
        try:
            value = float(text)
        except ValueError:
            raise UsageError(f"{name}={text!r}: expected a number") from None
    return checked(name, value)


def checked(name: str, value: Any) -> Any:
    """``value`` as input ``name``'s type, if its check passes; ValueError otherwise."""
    spec = input_named(name)
    if spec.kind is float and isinstance(value, int | float) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, spec.kind) or not spec.check(value):
        rule = f" ({spec.rule})" if spec.rule else ""
        raise UsageError(f"{name}={value!r}: out of range{rule}")
    return value


def input_named(name: str) -> Input:
    if name not in INPUTS:
        raise UsageError(f"unknown input {name!r}: choose from {', '.join(INPUTS)}")
    return INPUTS[name]


def defaults() -> dict[str, Any]:
    return {name: spec.default for name, spec in INPUTS.items()}


def plant_params(sample: dict[str, Any]) -> TwipParams:
    """The real (perturbed) plant of a sample, with its torque limit."""
    changes = {
        param: getattr(_NOMINAL, param) * (1.0 + sample[name])
        for name, param in PLANT_ERRORS.items()
        if sample[name] != 0.0
    }
    return dataclasses.replace(
        _NOMINAL, motor_torque_limit_Nm=sample["motor_torque_limit_Nm"], **changes
    )


def hinf_weights(sample: dict[str, Any]) -> HInfWeights:
    return HInfWeights(**{name: sample[name] for name in WEIGHTS})


def validate(sample: dict[str, Any]) -> None:
    """ValueError (one line) if the sample cannot run: a bad value or bad weights together."""
    for name in INPUTS:
        checked(name, sample[name])
    if round(sample["duration_s"] * sample["rate_hz"]) < 1:
        raise UsageError("duration is shorter than one control period")
    hinf_weights(sample)
