"""``twip-hil replay``: the run summary, export, plot and counterfactual of a log.

Everything is computed from the log alone (read by ``twip_hil.record.logread``, which salvages
unfinished and damaged files); the summary is ``twip_hil.record.summary``, ``--verify`` is
``twip_hil.record.verify``. Time axis: ``t_s`` is seconds from the log start.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from twip_hil.control import loading
from twip_hil.control.guard import ControllerFault, GuardedController
from twip_hil.control.model import saturate
from twip_hil.plot import (
    ASKED_LABEL,
    DEFAULT_DPI,
    DEFAULT_SIZE_IN,
    Mark,
    PlotUnavailable,
    panel_title,
    plot_panels,
    push_mark,
)
from twip_hil.record.logread import Log, LogError, Window
from twip_hil.record.messages import event_category
from twip_hil.record.summary import SUMMARY_TOPICS, fmt, render, summary_of
from twip_hil.record.tables import topic_rows
from twip_hil.record.verify import Verification, verify

# -- counterfactual --------------------------------------------------------------------------


def parse_weights(text: str) -> dict[str, float]:
    """``w1s=0.5,gamma=4`` -> {"w1s": 0.5, "gamma": 4.0}; LogError on bad syntax."""
    weights: dict[str, float] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            weights[key.strip()] = float(value)
        except ValueError:
            raise LogError(f"--weights: expected name=number, got {item!r}") from None
    return weights


def counterfactual(
    log: Log,
    controller: str | None,
    weight_overrides: dict[str, float],
    window: Window | None = None,
    options: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], list[float]]:
    """What another controller (a SPEC, with ``options``) or tuning would have asked on the
    same logged inputs. Without ``controller``, the run's own, with its recorded options
    unless ``options`` are given.

    Returns its summary (torque statistics and the difference from the recorded
    tau_asked_Nm) and the torque per /control cycle of ``window``.
    """
    run = log.run
    params = run.twip_params()
    name = controller or run.need("controller")
    if controller is None:  # the run's own: as it was loaded, with its options unless given
        if run.controller_source is not None:
            name = loading.logged_spec(name, run.controller_source)
        if options is None:
            options = {} if run.controller_source is None else run.need("controller_options")
    weights = None
    if name == "hinf" or weight_overrides:  # the run's weights, changed as asked
        weights = run.hinf_weights()
        known = {f.name for f in dataclasses.fields(weights)}
        unknown = sorted(set(weight_overrides) - known)
        if unknown:
            raise LogError(
                f"--weights: unknown {', '.join(unknown)} (known: {', '.join(sorted(known))})"
            )
    try:
        if weights is not None:
            weights = dataclasses.replace(weights, **weight_overrides)
        options = loading.options_for(name, options or {}, weights)
        built, _ = loading.build(name, params, run.need("rate_hz"), options)
    except ValueError as error:
        raise LogError(str(error)) from None
    ctrl = GuardedController(built)
    control = log.messages("/control", window)
    try:
        ctrl.reset()
        tau = [
            ctrl.evaluate(
                m["theta_rad"], m["theta_dot_rad_s"], m["phi_dot_rad_s"], m["phi_dot_ref_rad_s"]
            )[0]
            for _, m in control
        ]
    except ControllerFault as fault:
        raise LogError(f"--controller: {fault}") from None
    recorded = np.array([m.get("tau_asked_Nm") for _, m in control], dtype=float)
    diff = np.array(tau, dtype=float) - recorded
    summary = {
        "controller": name,
        "weights": dataclasses.asdict(weights) if name == "hinf" and weights is not None else None,
        "cycles": len(tau),
        "tau_asked_Nm": {
            "max_abs": float(np.max(np.abs(tau))) if tau else None,
            "saturated_fraction": (
                sum(1 for v in tau if saturate(params, v) != v) / len(tau) if tau else None
            ),
        },
        "difference_from_recorded_Nm": {
            "rms": float(np.sqrt(np.nanmean(diff**2))) if tau else None,
            "max_abs": float(np.nanmax(np.abs(diff))) if tau else None,
        },
    }
    return summary, tau


# -- export and plot -------------------------------------------------------------------------


def csv_name(topic: str) -> str:
    """/drive/left/state -> drive_left_state.csv"""
    return topic.strip("/").replace("/", "_") + ".csv"


def export_csv(
    log: Log,
    directory: Path,
    window: Window | None = None,
    topics: Sequence[str] | None = None,
) -> list[Path]:
    """One CSV per topic (``topics``, or all): ``tables.topic_rows``'s columns, into
    ``directory``, made if absent (its parent must exist)."""
    directory.mkdir(exist_ok=True)
    written = []
    for topic in sorted(log.raw) if topics is None else topics:
        columns, rows = topic_rows(log, topic, window)
        if not rows:
            continue
        path = directory / csv_name(topic)
        with path.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=columns, restval="")
            writer.writeheader()
            for row in rows:
                writer.writerow({**row, "t_s": f"{row['t_s']:.9f}"})
        written.append(path)
    return written


def _nan_for_null(values: list[Any]) -> list[float]:
    return [v if isinstance(v, int | float) else math.nan for v in values]


PUSH_TEXT = re.compile(r"push of ([-+0-9.eE]+) N m")


def plot_log(
    log: Log,
    out: Path,
    window: Window | None = None,
    counterfactual_tau: tuple[str, list[float]] | None = None,
    *,
    dpi: int = DEFAULT_DPI,
    size_in: tuple[float, float] = DEFAULT_SIZE_IN,
) -> Path:
    """The paper's panels from /control; pushes and faults marked, titled and labelled as
    ``sim --plot`` does from the run's metadata.

    The extra torque line is the counterfactual when given, else the torque asked when the
    actuator saturated it.
    """
    control = log.messages("/control", window)
    if not control:
        raise LogError(f"{log.path.name}: no /control messages to plot")
    t = [t for t, _ in control]

    def series(name: str) -> list[float]:
        return _nan_for_null([m.get(name) for _, m in control])

    tau_sent = series("tau_sent_Nm")
    tau_asked = series("tau_asked_Nm")
    extra = counterfactual_tau
    if extra is None and any(a != s for a, s in zip(tau_asked, tau_sent, strict=True)):
        extra = (ASKED_LABEL, tau_asked)
    marks = []
    for t_s, m in log.messages("/events", window):
        category, text = event_category(m)
        push = PUSH_TEXT.match(text) if category == "push" else None
        if push is not None:
            marks.append(push_mark(t_s, float(push.group(1))))
        elif category == "fault":
            marks.append(Mark(t_s, "fault"))
    thetas = series("theta_rad")
    run = log.run  # a log without parameters: no limit line
    limit_Nm = None if run.params is None else run.twip_params().pair_torque_limit_Nm
    try:
        return plot_panels(
            out,
            t,
            thetas,
            series("theta_dot_rad_s"),
            series("phi_dot_rad_s"),
            tau_sent,
            marks=marks,
            extra_tau=extra,
            title=_title(log, math.degrees(thetas[0])),
            tau_limit_Nm=limit_Nm,
            dpi=dpi,
            size_in=size_in,
        )
    except (PlotUnavailable, ValueError, OSError) as error:
        raise LogError(f"--plot: {error}") from None


def _title(log: Log, theta_first_deg: float) -> str:
    """Scenario, controller, theta0 and rate from the metadata, as ``sim`` titles its plot;
    a run's theta0 is the emulated robot's start, or else the first inclination measured."""
    run = log.run
    sim = (run.config or {}).get("sim")
    if isinstance(sim, dict):
        scenario, theta0 = sim.get("scenario") or "sim", sim.get("theta0_deg")
    else:
        robot = run.emulated_robot or {}
        scenario = "run, emulated robot" if robot else "run"
        theta0 = robot.get("theta0_deg", round(theta_first_deg, 1))
    return panel_title(
        scenario,
        run.controller or "?",
        theta0 if isinstance(theta0, int | float) else None,
        run.rate_hz,
    )


# -- the replay command -------------------------------------------------------------------


def render_counterfactual(cf: dict[str, Any]) -> str:
    """The readable lines of a ``counterfactual`` summary."""
    tau = cf["tau_asked_Nm"]
    diff = cf["difference_from_recorded_Nm"]
    tuning = ""
    if cf["weights"]:
        tuning = " (" + ", ".join(f"{k}={v:g}" for k, v in cf["weights"].items()) + ")"
    saturated = tau["saturated_fraction"]
    return "\n".join(
        [
            f"counterfactual: {cf['controller']}{tuning} on the {cf['cycles']} logged inputs",
            f"  tau asked   max |tau| {fmt(tau['max_abs'], '.3f')} N m, beyond the limit in "
            f"{fmt(None if saturated is None else 100 * saturated, '.1f')} % of cycles",
            f"  vs recorded rms difference {fmt(diff['rms'], '.4f')} N m, max "
            f"{fmt(diff['max_abs'], '.4f')} N m",
        ]
    )


@dataclass(frozen=True)
class ReplayRequest:
    """What ``twip-hil replay`` is to make of a log. LogError, on creation, for a request
    that cannot be carried out as given, before any log is read."""

    check: bool = False  # --verify
    csv_dir: Path | None = None
    csv_topics: Sequence[str] = ()
    plot_path: Path | None = None
    window: Window = field(default_factory=Window)
    weights: str | None = None  # --weights K=V,...
    controller: str | None = None  # a counterfactual SPEC
    controller_options: dict[str, Any] | None = None
    dpi: int = DEFAULT_DPI
    size_in: tuple[float, float] = DEFAULT_SIZE_IN

    def __post_init__(self) -> None:
        for name, value in (("--start", self.window.start_s), ("--end", self.window.end_s)):
            if value is not None and not math.isfinite(value):
                raise LogError(f"{name} must be a finite number of seconds, got {value!r}")
        start_s, end_s = self.window.start_s, self.window.end_s
        if start_s is not None and end_s is not None and start_s >= end_s:
            raise LogError("--start must be before --end")
        if self.csv_topics and self.csv_dir is None:
            raise LogError("--topic selects what --csv writes: give --csv DIR too")
        if self.csv_dir is not None and not self.csv_dir.absolute().parent.is_dir():
            # a typo in the path would otherwise grow a tree of directories
            raise LogError(f"--csv {self.csv_dir}: no directory {self.csv_dir.absolute().parent}")
        self.weight_overrides()  # refused now, not after the log is read

    def weight_overrides(self) -> dict[str, float]:
        return parse_weights(self.weights) if self.weights else {}

    @property
    def topics(self) -> frozenset[str] | None:
        """The topics to keep when reading the log (None: all)."""
        return None if self.check or self.csv_dir is not None else SUMMARY_TOPICS

    @property
    def counterfactual(self) -> bool:
        return any(x is not None for x in (self.weights, self.controller, self.controller_options))


@dataclass(frozen=True)
class Replayed:
    """What ``replay`` made of a log, for the command line to print."""

    log: Log
    request: ReplayRequest
    summary: dict[str, Any]  # the run summary
    counterfactual: dict[str, Any] | None
    csv_files: list[Path] | None  # written, with --csv
    plot: Path | None  # drawn, with --plot
    verification: Verification | None  # with --verify

    def report(self) -> dict[str, Any]:
        """``replay --json``: the run summary, with the counterfactual's if asked."""
        cf = {} if self.counterfactual is None else {"counterfactual": self.counterfactual}
        return self.summary | cf

    def verify_failure(self) -> tuple[str, bool] | None:
        """The line on --verify's mismatch, and whether it lies past the damage of a file
        that lost records there (then it says nothing of the run); None without one."""
        mismatch = self.verification.mismatch if self.verification else None
        if mismatch is None:
            return None
        damage_s = self.log.damage_start_s
        if damage_s is not None and mismatch.t_s >= damage_s:
            return (
                f"verify cannot go past the damage at t = {damage_s:.3f} s (records missing "
                f"there): {mismatch.line()}"
            ), True
        return f"verify failed: {mismatch.line()}", False

    def text(self) -> str:
        """``replay``: the rendered summary, then a line for each thing made or checked."""
        lines = [render(self.log, self.summary, self.request.window)]
        if self.counterfactual is not None:
            lines.append(render_counterfactual(self.counterfactual))
        if self.csv_files is not None:
            lines.append(f"csv: {len(self.csv_files)} files in {self.request.csv_dir}")
        if self.plot is not None:
            lines.append(f"plot: {self.plot}")
        if self.verification is not None:
            lines += [f"verify: {line}" for line in self.verification.checks]
            if not self.verification.checks and self.verification.mismatch is None:
                lines.append("verify: nothing to compare (no /control, /imu or drive messages)")
        return "\n".join(lines)


def replay(log: Log, request: ReplayRequest) -> Replayed:
    """The summary, counterfactual, CSV, plot and verification ``request`` asks of ``log``
    (read with ``request.topics``); LogError for what cannot be done."""
    window = request.window
    summary = summary_of(log, window)
    cf_summary, cf_tau = None, None
    if request.counterfactual:
        cf_summary, cf_tau = counterfactual(
            log, request.controller, request.weight_overrides(), window, request.controller_options
        )
    files = None
    if request.csv_dir is not None:
        unknown = [t for t in request.csv_topics if t not in log.times]
        if unknown:
            known = ", ".join(sorted(log.times))
            raise LogError(f"--topic {unknown[0]}: not in this log; its topics: {known}")
        topics = list(dict.fromkeys(request.csv_topics)) or None
        try:
            files = export_csv(log, request.csv_dir, window, topics)
        except OSError as error:
            raise LogError(f"--csv: {error}") from None
    drawn = None
    if request.plot_path is not None:
        label = f"{cf_summary['controller']} (counterfactual)" if cf_summary else ""
        extra = (label, cf_tau) if cf_tau is not None else None
        drawn = plot_log(
            log, request.plot_path, window, extra, dpi=request.dpi, size_in=request.size_in
        )
    verification = verify(log) if request.check else None
    return Replayed(log, request, summary, cf_summary, files, drawn, verification)
