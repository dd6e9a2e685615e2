"""One batch of samples through the batch simulator: what a worker process or Dask task runs.

The samples of a batch share a controller, a rate and a duration (``batch_key``); everything
else may differ per sample. Results depend on the samples alone (the noise seed is derived from
each sample's own inputs), so a sample gives the same outcome in any batch, process or cluster.
"""

from __future__ import annotations

import hashlib
import math
from typing import Any

import numpy as np

from twip_hil.campaign import inputs
from twip_hil.control import loading
from twip_hil.control.batch import (
    BatchHInf,
    BatchLqr,
    BatchPlant,
    BatchRuns,
    BatchScalar,
    BatchVectorized,
    simulate_batch,
)
from twip_hil.control.model import TwipParams

OUTCOMES = (
    "recovered",
    "settling_time_s",
    "fell_at_s",
    "max_abs_theta_deg",
    "peak_abs_tau_Nm",
    "saturated_fraction",
    "phi_dot_final_rad_s",
    "tail_rms_theta_deg",
    "tail_rms_tau_Nm",
)
"""Outcome columns: recovered (|theta| < 2 deg from the settling time to the end, never on the
ground), settling time (null: never settled, or fell), the fall's time (null: none), max
|theta|, peak |tau| applied (both motors), the fraction of cycles saturated, the last phi_dot,
RMS of theta and of tau over the last 20 % of the run (null if it fell)."""

_NOMINAL = TwipParams()


def batch_key(sample: dict[str, Any]) -> tuple[str, float, float]:
    """Samples stepped together must share these."""
    return sample["controller"], sample["rate_hz"], sample["duration_s"]


def sample_key(sample: dict[str, Any]) -> tuple[Any, ...]:
    """What identifies a sample (its inputs, duration and seed): the resume key."""
    return tuple(sample[name] for name in (*inputs.INPUTS, *inputs.RUN_KEYS))


def noise_seed(sample: dict[str, Any]) -> int:
    """The gyro noise's seed: the campaign's seed and the sample's inputs, hashed."""
    digest = hashlib.blake2b(repr(sample_key(sample)).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def run_batch(samples: list[dict[str, Any]]) -> dict[str, list[Any]]:
    """The outcome columns (OUTCOMES) of ``samples``, in their order."""
    controller_name, rate_hz, duration_s = batch_key(samples[0])
    if any(batch_key(s) != batch_key(samples[0]) for s in samples):
        raise ValueError("a batch mixes controllers, rates or durations")

    def column(name: str, scale: float = 1.0) -> np.ndarray:
        return np.array([float(s[name]) * scale for s in samples])

    controller = batch_controller(controller_name, rate_hz, samples)
    runs = BatchRuns(
        theta0_rad=np.radians(column("theta0_deg")),
        theta_dot0_rad_s=column("theta_dot0"),
        phi_dot0_rad_s=column("phi_dot0"),
        phi_dot_ref_rad_s=column("phi_dot_ref"),
        push_Nm=column("push_Nm"),
        push_start_s=column("push_t_s"),
        push_duration_s=column("push_s"),
        delay_s=column("delay_ms", 1e-3),
        gyro_noise_rad_s=column("gyro_noise"),
        noise_seed=np.array([noise_seed(s) for s in samples], dtype=np.uint64),
        quantize=np.array([s["quantize"] for s in samples], dtype=bool),
    )
    result = simulate_batch(
        BatchPlant([inputs.plant_params(s) for s in samples]),
        controller,
        runs,
        rate_hz=rate_hz,
        duration_s=duration_s,
        tilt_limit_rad=math.radians(inputs.TILT_LIMIT_DEG),
    )
    degrees = math.degrees(1.0)
    fell_at = np.where(result.fell, result.cycles_run * result.period_s, np.nan)
    return {
        "recovered": result.recovered.tolist(),
        "settling_time_s": _nullable(result.settling_time_s),
        "fell_at_s": _nullable(fell_at),
        "max_abs_theta_deg": (result.max_abs_theta_rad * degrees).tolist(),
        "peak_abs_tau_Nm": result.peak_abs_tau_Nm.tolist(),
        "saturated_fraction": result.saturated_fraction.tolist(),
        "phi_dot_final_rad_s": result.phi_dot_final_rad_s.tolist(),
        "tail_rms_theta_deg": _nullable(result.tail_rms_theta_rad * degrees),
        "tail_rms_tau_Nm": _nullable(result.tail_rms_tau_Nm),
    }


def batch_controller(
    spec: str, rate_hz: float, samples: list[dict[str, Any]]
) -> BatchHInf | BatchLqr | BatchScalar | BatchVectorized:
    """The built-ins on arrays; any other SPEC built as ``run`` builds it (nominal model, the
    batch's rate, no options) and reset: one for the batch if it has a vectorized form
    (``torque_batch``), else one per sample, stepped in turn."""
    if spec == "hinf":
        return BatchHInf(_NOMINAL, [inputs.hinf_weights(s) for s in samples])
    if spec == "lqr":
        return BatchLqr(_NOMINAL)

    def built() -> Any:
        controller, _source = loading.build(spec, _NOMINAL, rate_hz)
        reset = getattr(controller, "reset", None)
        if callable(reset):
            reset()
        return controller

    first = built()
    if callable(getattr(first, "torque_batch", None)):
        return BatchVectorized(first)
    return BatchScalar([first, *(built() for _ in samples[1:])])


def check_controllers(specs: set[str], rate_hz: set[float]) -> None:
    """Each SPEC builds (ControllerSpecError otherwise): before any sample runs."""
    for spec in specs - {"hinf", "lqr"}:
        for rate in rate_hz:
            loading.build(spec, _NOMINAL, rate)


def _nullable(values: np.ndarray) -> list[float | None]:
    return [None if math.isnan(v) else v for v in values.tolist()]


def robot_s(sample: dict[str, Any], outcome: dict[str, Any]) -> float:
    """Simulated seconds of one sample: to its fall, or its whole duration."""
    fell_at = outcome["fell_at_s"]
    return fell_at if fell_at is not None else sample["duration_s"]
