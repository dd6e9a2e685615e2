"""``replay --verify``: recompute what the log says from what the log recorded.

The controller is re-run from every logged /control input with the logged parameters and
weights, and its torque compared bit for bit with the logged ``tau_asked_Nm``.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from typing import Any

from twip_hil.logread import Log, LogError


@dataclass(frozen=True)
class Mismatch:
    """The first place where the log disagrees with a recomputation."""

    topic: str
    t_s: float
    what: str
    logged: Any
    recomputed: Any

    def line(self) -> str:
        return (
            f"{self.topic} at t = {self.t_s:.6f} s: {self.what} logged {self.logged!r}, "
            f"recomputed {self.recomputed!r}"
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
    from twip_hil.model import TwipParams

    return _from_metadata(log, "params", TwipParams)


def logged_weights(log: Log) -> Any:
    """The HInfWeights of the run metadata."""
    from twip_hil.controller import HInfWeights

    return _from_metadata(log, "weights", HInfWeights)


def _from_metadata(log: Log, key: str, cls: Any) -> Any:
    text = log.run.get(key)
    if text is None:
        raise LogError(f"{log.path.name}: the run metadata has no {key}")
    try:
        return cls(**json.loads(text))
    except (ValueError, TypeError) as error:
        raise LogError(f"{log.path.name}: the run metadata's {key} are unusable: {error}") from None


def verify_controller(log: Log) -> tuple[str, Mismatch | None]:
    """Recompute every /control tau_asked_Nm from its logged inputs, bit for bit."""
    from twip_hil.controller import make_controller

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
            return "", Mismatch("/control", t, "inputs", m, f"no torque: {error}")
        if not _same_bits(m.get("tau_asked_Nm"), tau):
            return "", Mismatch("/control", t, "tau_asked_Nm", m.get("tau_asked_Nm"), tau)
    names = ", ".join(sorted(str(n) for n in controllers)) or "none"
    return f"/control: {len(control)} torques recomputed bit for bit ({names})", None


def verify(log: Log) -> Verification:
    """Every check --verify runs, stopping at the first mismatch."""
    result = Verification()
    for check in (verify_controller,):
        line, mismatch = check(log)
        if mismatch is not None:
            result.mismatch = mismatch
            break
        result.checks.append(line)
    return result
