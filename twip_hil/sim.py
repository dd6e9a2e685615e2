"""Pure simulation: the controller against the model, no serial devices, on simulated time.

The controller runs at ``rate_hz`` and its torque is held (zero-order hold) while the plant is
integrated in RK4 steps of at most 1 ms; the torque is saturated at the motor pair's limit.
Pushes enter as the paper's disturbance torque tau_p (eqs. 1-2): like the motor torque, so a
positive push drives the wheels forward and tips the pendulum backward.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from twip_hil.clock import SimClock
from twip_hil.control import loading
from twip_hil.control.controller import Evaluating, HInfWeights
from twip_hil.control.guard import ControllerFault, GuardedController
from twip_hil.control.model import (
    GROUND_DEG,
    State,
    TwipParams,
    control_steps,
    rk4_step,
    saturate,
)
from twip_hil.errors import UsageError
from twip_hil.host.config import RANGES, SIM_RANGES
from twip_hil.record.messages import control_message, loop_message, truth_message
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.recorder import Recorder

RATE_HZ = SIM_RANGES["rate_hz"]
DURATION_S = SIM_RANGES["duration_s"]
PUSH_NM = SIM_RANGES["push_Nm"]

FIG4_PUSH_NM = 10.3
"""The fig4 push: 0.2 s of 10.3 N m tips the robot, balancing at 100 Hz under the 8 N m limit,
to 47.0-47.5 degrees, the paper's "48 degrees approximately". The response is steep in the
magnitude: 10.0 N m gives 42 degrees, 10.6 N m 54 degrees, 12 N m topples it."""


@dataclass(frozen=True)
class Push:
    """A disturbance torque tau_p of ``torque_Nm`` over [start_s, start_s + duration_s)."""

    start_s: float
    torque_Nm: float
    duration_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_s) and self.start_s >= 0):
            raise UsageError(f"push start must be a time >= 0 s, got {self.start_s!r}")
        if not PUSH_NM.contains(self.torque_Nm):
            raise UsageError(f"push torque must be {PUSH_NM.describe()}, got {self.torque_Nm!r}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise UsageError(f"push duration must be positive, got {self.duration_s!r}")

    def torque_at(self, t_s: float) -> float:
        return self.torque_Nm if self.start_s <= t_s < self.start_s + self.duration_s else 0.0


def parse_push(text: str) -> Push:
    """``T:TORQUE:DURATION`` (seconds, N m, seconds), e.g. ``5:10.3:0.2``."""
    parts = text.split(":")
    if len(parts) != 3:
        raise UsageError(f"--push {text!r}: expected T:TORQUE:DURATION, e.g. 5:10.3:0.2")
    try:
        start_s, torque_Nm, duration_s = (float(p) for p in parts)
    except ValueError:
        raise UsageError(f"--push {text!r}: T, TORQUE and DURATION must be numbers") from None
    try:
        return Push(start_s, torque_Nm, duration_s)
    except ValueError as exc:
        raise UsageError(f"--push {text!r}: {exc}") from None


@dataclass(frozen=True)
class SimConfig:
    """One simulated run. Defaults: the paper's first experiment (fig. 3)."""

    theta0_deg: float = 76.0
    duration_s: float = 10.0
    rate_hz: float = 100.0
    phi_dot_ref_rad_s: float = 0.0
    pushes: tuple[Push, ...] = ()
    controller: str = "hinf"  # a SPEC (``control.loading``)
    controller_options: dict[str, Any] = field(default_factory=dict)
    scenario: str | None = "fig3"
    tilt_limit_deg: float = GROUND_DEG

    def __post_init__(self) -> None:
        if not RATE_HZ.contains(self.rate_hz):
            raise UsageError(f"rate must be {RATE_HZ.describe()}, got {self.rate_hz!r}")
        if not DURATION_S.contains(self.duration_s):
            raise UsageError(f"duration must be {DURATION_S.describe()}, got {self.duration_s!r}")
        if round(self.duration_s * self.rate_hz) < 1:
            raise UsageError("duration is shorter than one control period")
        if not (math.isfinite(self.theta0_deg) and abs(self.theta0_deg) < self.tilt_limit_deg):
            raise UsageError(
                f"theta0 must lie within +-{self.tilt_limit_deg:g} degrees, got {self.theta0_deg!r}"
            )
        phi_dot_ref = RANGES["loop"]["phi_dot_ref_rad_s"]
        if not phi_dot_ref.contains(self.phi_dot_ref_rad_s):
            raise UsageError(
                f"phi_dot_ref must be {phi_dot_ref.describe()}, got {self.phi_dot_ref_rad_s!r}"
            )
        if not (isinstance(self.controller, str) and self.controller.strip()):
            raise UsageError(f"controller must be a SPEC (e.g. hinf), got {self.controller!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


SCENARIOS: dict[str, SimConfig] = {
    "fig3": SimConfig(theta0_deg=76.0, duration_s=10.0, scenario="fig3"),
    "fig4": SimConfig(
        theta0_deg=60.0,
        duration_s=40.0,
        pushes=tuple(Push(5.0 * (i + 1), FIG4_PUSH_NM * (-1) ** i, 0.2) for i in range(6)),
        scenario="fig4",
    ),
}
"""The paper's experiments: fig3 (76 degrees from rest) and fig4 (60 degrees, then six pushes
alternating in direction every 5 s and 10 s to recover)."""


@dataclass
class Trace:
    """The run sampled at every control instant; ``fault`` says why (and ``fault_t_s`` when)
    it ended early, if it did."""

    t_s: list[float] = field(default_factory=list)
    phi_rad: list[float] = field(default_factory=list)
    theta_rad: list[float] = field(default_factory=list)
    phi_dot_rad_s: list[float] = field(default_factory=list)
    theta_dot_rad_s: list[float] = field(default_factory=list)
    tau_asked_Nm: list[float] = field(default_factory=list)
    tau_Nm: list[float] = field(default_factory=list)
    tau_push_Nm: list[float] = field(default_factory=list)
    fault: str | None = None
    fault_t_s: float | None = None


def _push_torque(pushes: tuple[Push, ...], t_s: float) -> float:
    return sum(p.torque_at(t_s) for p in pushes)


def simulate(
    params: TwipParams,
    controller: Evaluating,
    config: SimConfig,
    *,
    recorder: Recorder | None = None,
    clock: SimClock | None = None,
) -> Trace:
    """Run ``config`` from rest at theta0; record every cycle when given a recorder.

    The run ends early, with ``Trace.fault`` set, once |theta| passes the tilt limit (the
    pendulum is on the ground), or once the controller faults: a ``GuardedController``'s
    exception or non-finite torque. ``clock``, if given, is advanced to each control instant.
    """
    period_s, substeps, dt_s = control_steps(config.rate_hz)
    cycles = round(config.duration_s * config.rate_hz)
    tilt_limit_rad = math.radians(config.tilt_limit_deg)
    pushes = tuple(sorted(config.pushes, key=lambda p: p.start_s))
    next_push = 0
    ref = config.phi_dot_ref_rad_s
    state: State = (0.0, math.radians(config.theta0_deg), 0.0, 0.0)
    trace = Trace()

    for cycle in range(cycles):
        t_s = cycle * period_s
        if clock is not None:
            clock.sleep_until(t_s)
        phi, theta, phi_dot, theta_dot = state
        started_ns = time.perf_counter_ns()
        try:
            tau_asked, terms = controller.evaluate(theta, theta_dot, phi_dot, ref)
        except ControllerFault as fault:
            trace.fault, trace.fault_t_s = str(fault), t_s
            if recorder is not None:
                if fault.details:
                    recorder.event("error", "traceback", fault.details, t_s=t_s)
                recorder.event("error", "fault", trace.fault, t_s=t_s)
            break
        tau = saturate(params, tau_asked)
        compute_us = (time.perf_counter_ns() - started_ns) / 1000.0
        tau_push = _push_torque(pushes, t_s)

        trace.t_s.append(t_s)
        trace.phi_rad.append(phi)
        trace.theta_rad.append(theta)
        trace.phi_dot_rad_s.append(phi_dot)
        trace.theta_dot_rad_s.append(theta_dot)
        trace.tau_asked_Nm.append(tau_asked)
        trace.tau_Nm.append(tau)
        trace.tau_push_Nm.append(tau_push)
        if recorder is not None:
            _record_cycle(
                recorder,
                controller.name,
                cycle,
                t_s,
                period_s,
                compute_us,
                state,
                ref,
                tau_asked,
                tau,
                tau_push,
                terms,
            )

        for step in range(substeps):
            t_step = t_s + step * dt_s
            while next_push < len(pushes) and pushes[next_push].start_s < t_step + dt_s:
                push = pushes[next_push]
                if recorder is not None:
                    recorder.event(
                        "info",
                        "push",
                        f"push of {push.torque_Nm:+g} N m for {push.duration_s:g} s",
                        t_s=push.start_s,
                    )
                next_push += 1
            state = rk4_step(params, state, tau, _push_torque(pushes, t_step + 0.5 * dt_s), dt_s)

        if not abs(state[1]) < tilt_limit_rad:
            trace.fault = f"tilt beyond {config.tilt_limit_deg:g} degrees: the robot fell"
            trace.fault_t_s = (cycle + 1) * period_s
            if recorder is not None:
                recorder.event("error", "fault", trace.fault, t_s=trace.fault_t_s)
            break
    return trace


def _record_cycle(
    recorder: Recorder,
    controller_name: str,
    cycle: int,
    t_s: float,
    period_s: float,
    compute_us: float,
    state: State,
    phi_dot_ref: float,
    tau_asked: float,
    tau: float,
    tau_push: float,
    terms: dict[str, float],
) -> None:
    phi, theta, phi_dot, theta_dot = state
    control = control_message(
        theta_rad=theta,
        theta_dot_rad_s=theta_dot,
        phi_dot_rad_s=phi_dot,
        phi_dot_ref_rad_s=phi_dot_ref,
        tau_asked_Nm=tau_asked,
        tau_sent_Nm=tau,
        controller=controller_name,
        terms=terms,
    )
    recorder.write("/control", control, t_s)
    timing = loop_message(
        cycle=cycle,
        period_us=period_s * 1e6,
        compute_us=compute_us,
        io_us=0.0,
        overrun=False,
        missed=0,
        wake_late_us=0.0,
        cpu_us=compute_us,
        gc_in_cycle=0,
    )
    recorder.write("/loop", timing, t_s)
    truth = truth_message(
        phi_rad=phi,
        theta_rad=theta,
        phi_dot_rad_s=phi_dot,
        theta_dot_rad_s=theta_dot,
        tau_Nm=tau,
        tau_push_Nm=tau_push,
    )
    recorder.write("/plant/truth", truth, t_s)


def run_sim(
    config: SimConfig,
    log_path: Path | None,
    *,
    params: TwipParams | None = None,
    weights: HInfWeights | None = None,
    command_line: str = "",
) -> tuple[Trace, Path]:
    """Simulate ``config`` and record it to an MCAP log at ``log_path`` (None: a default
    name); returns the trace and the log's path. LogPathError (a ValueError) when the log
    cannot be created, LogWriteError when writing it fails."""
    params = params if params is not None else TwipParams()
    weights = weights if weights is not None else HInfWeights()
    options = loading.options_for(config.controller, config.controller_options, weights)
    built, source = loading.build(config.controller, params, config.rate_hz, options)
    controller = GuardedController(built)
    controller.reset()
    clock = SimClock()
    metadata = RunMetadata.for_controller(
        source,
        options,
        command_line=command_line,
        config={"sim": config.to_dict()},
        params=dataclasses.asdict(params),
        weights=dataclasses.asdict(weights),
        rate_hz=float(config.rate_hz),
    )
    with Recorder(log_path, clock, metadata) as recorder, recorder.finish_on_signals():
        trace = simulate(params, controller, config, recorder=recorder, clock=clock)
    return trace, recorder.close()


def config_for(
    scenario: str,
    *,
    theta0_deg: float | None = None,
    duration_s: float | None = None,
    rate_hz: float = 100.0,
    phi_dot_ref_rad_s: float = 0.0,
    controller: str = "hinf",
    controller_options: dict[str, Any] | None = None,
    pushes: list[str] | tuple[str, ...] = (),
) -> SimConfig:
    """A scenario with the command line's changes (``pushes`` as T:TORQUE:DURATION texts,
    replacing the scenario's); ValueError for an unknown scenario or a bad value."""
    if scenario not in SCENARIOS:
        raise UsageError(f"unknown scenario {scenario!r}: choose one of {', '.join(SCENARIOS)}")
    changes: dict[str, Any] = {
        "rate_hz": rate_hz,
        "phi_dot_ref_rad_s": phi_dot_ref_rad_s,
        "controller": controller,
        "controller_options": dict(controller_options or {}),
    }
    if theta0_deg is not None:
        changes["theta0_deg"] = theta0_deg
    if duration_s is not None:
        changes["duration_s"] = duration_s
    if pushes:
        changes["pushes"] = tuple(parse_push(p) for p in pushes)
    return dataclasses.replace(SCENARIOS[scenario], **changes)


def plot_trace(
    trace: Trace,
    config: SimConfig,
    path: Path,
    *,
    params: TwipParams | None = None,
    dpi: int | None = None,
    size_in: tuple[float, float] | None = None,
) -> None:
    """The paper's panels of a simulated run, its pushes and fault marked, titled with the
    scenario, controller, theta0 and rate (``replay --plot`` of its log draws the same)."""
    from twip_hil import plot

    marks = [
        plot.push_mark(p.start_s, p.torque_Nm)
        for p in config.pushes
        if p.start_s < config.duration_s  # the pushes the run lived to see, as its log has
    ]
    if trace.fault_t_s is not None:
        marks.append(plot.Mark(trace.fault_t_s, "fault"))
    saturated = any(a != s for a, s in zip(trace.tau_asked_Nm, trace.tau_Nm, strict=True))
    plot.plot_panels(
        path,
        trace.t_s,
        trace.theta_rad,
        trace.theta_dot_rad_s,
        trace.phi_dot_rad_s,
        trace.tau_Nm,
        marks=marks,
        extra_tau=(plot.ASKED_LABEL, trace.tau_asked_Nm) if saturated else None,
        title=plot.panel_title(
            config.scenario or "sim", config.controller, config.theta0_deg, config.rate_hz
        ),
        tau_limit_Nm=(params or TwipParams()).pair_torque_limit_Nm,
        dpi=dpi or plot.DEFAULT_DPI,
        size_in=size_in or plot.DEFAULT_SIZE_IN,
    )
