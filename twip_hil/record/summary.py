"""The run summary (the DESIGN.md contract) of a log, and its readable rendering.

Time axis: ``t_s`` is seconds from the log start, the earliest message's log_time.

Run summary (the DESIGN.md contract), derived as follows:
- ``cycles``: /loop messages (one per control cycle); /control messages if there is no /loop.
- ``rate_hz``: the configured rate (``rate_hz`` of the twip-hil.run metadata); without it the
  achieved mean rate, (cycles - 1) / (last cycle time - first cycle time).
- ``duration_s``: last cycle time - first cycle time + 1 / rate_hz (the last cycle lasts one
  period), so N on-time cycles give N periods; 0 without cycles.
- ``period_us``: p50, p99 (linear interpolation) and max of /loop ``period_us``, over cycles
  with a finite positive period.
- ``overruns``: /loop messages with ``overrun`` true.
- ``theta_deg``: first, last and max |.| of /control ``theta_rad``, in degrees.
- ``settling_time_s``: t_s of the first /control sample after which |theta| stays below
  2 degrees (the first sample's t_s if it never leaves; null if the last sample is outside).
- ``tau_Nm``: max |tau_sent_Nm|; ``saturated_fraction``: the fraction of /control cycles with
  tau_sent_Nm != tau_asked_Nm.
- ``phi_dot_final_rad_s``: the last /control ``phi_dot_rad_s``.
- ``channels``: messages per topic; ``serial_errors``: /events named ``serial_error/<role>``
  per role (every role with serial traffic listed, 0 if none); ``faults``: /events named
  ``fault``, as {"t_s", "message"} in time order.
With ``--start``/``--end`` every figure covers only the messages inside the window.
"""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from twip_hil.record.logread import Log, Window, read_log
from twip_hil.record.messages import event_category

SETTLED_DEG = 2.0
SUMMARY_TOPICS = frozenset({"/control", "/loop", "/events"})


# -- summary ---------------------------------------------------------------------------------


def _round_s(t_s: float) -> float:
    return round(t_s, 9)


def _finite(values: list[Any]) -> list[float]:
    return [v for v in values if isinstance(v, int | float) and math.isfinite(v)]


def _percentiles(values: list[Any], *, positive: bool = False) -> dict[str, float | None]:
    finite = [v for v in _finite(values) if v > 0 or not positive]
    if not finite:
        return {"p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(finite, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(max(finite))}


def _settling_time_s(control: list[tuple[float, Any]]) -> float | None:
    limit = math.radians(SETTLED_DEG)
    last_outside = None
    for i, (_, m) in enumerate(control):
        theta = m.get("theta_rad")
        if not (isinstance(theta, int | float) and abs(theta) < limit):
            last_outside = i
    if last_outside is None:
        return _round_s(control[0][0])
    if last_outside == len(control) - 1:
        return None
    return _round_s(control[last_outside + 1][0])


def _serial_roles(topics: Any) -> set[str]:
    roles = set()
    for topic in topics:
        parts = topic.split("/")
        if len(parts) == 4 and parts[1] == "serial":
            roles.add(parts[2])
    return roles


def configured_rate_hz(log: Log) -> float | None:
    try:
        rate = float(log.run["rate_hz"])
    except (KeyError, ValueError):
        return None
    return rate if math.isfinite(rate) and rate > 0 else None


def summary_of(log: Log, window: Window | None = None) -> dict[str, Any]:
    """The run summary (module docstring) of ``log``, over ``window`` if given."""
    window = window or Window()
    control = log.messages("/control", window)
    loop = log.messages("/loop", window)
    events = log.messages("/events", window)
    cycle_times = [t for t, _ in (loop or control)]
    cycles = len(cycle_times)
    span_s = cycle_times[-1] - cycle_times[0] if cycles else 0.0
    rate_hz = configured_rate_hz(log)
    if rate_hz is None and cycles > 1 and span_s > 0:
        rate_hz = (cycles - 1) / span_s
    duration_s = span_s + (1.0 / rate_hz if rate_hz and cycles else 0.0)

    def field_of(messages: list[tuple[float, Any]], name: str) -> list[Any]:
        return [m.get(name) for _, m in messages]

    thetas = _finite(field_of(control, "theta_rad"))
    tau_sent = field_of(control, "tau_sent_Nm")
    tau_asked = field_of(control, "tau_asked_Nm")
    saturated = sum(1 for s, a in zip(tau_sent, tau_asked, strict=True) if s != a)
    phi_dots = _finite(field_of(control, "phi_dot_rad_s"))

    channels = {topic: len(log.times_s(topic, window)) for topic in log.times}
    channels = {topic: n for topic, n in channels.items() if n}
    serial_errors = dict.fromkeys(sorted(_serial_roles(channels)), 0)
    faults = []
    for t, m in events:
        name, text = event_category(m)
        if name.startswith("serial_error/"):
            role = name.removeprefix("serial_error/")
            serial_errors[role] = serial_errors.get(role, 0) + 1
        elif name == "fault":
            faults.append({"t_s": _round_s(t), "message": text})

    return {
        "duration_s": _round_s(duration_s),
        "cycles": cycles,
        "rate_hz": rate_hz,
        "period_us": _percentiles(field_of(loop, "period_us"), positive=True),
        "overruns": sum(1 for _, m in loop if m.get("overrun") is True),
        "theta_deg": {
            "initial": math.degrees(thetas[0]) if thetas else None,
            "final": math.degrees(thetas[-1]) if thetas else None,
            "max_abs": math.degrees(max(abs(v) for v in thetas)) if thetas else None,
        },
        "settling_time_s": _settling_time_s(control) if control else None,
        "tau_Nm": {
            "max_abs": max((abs(v) for v in _finite(tau_sent)), default=None),
            "saturated_fraction": saturated / len(control) if control else None,
        },
        "phi_dot_final_rad_s": phi_dots[-1] if phi_dots else None,
        "channels": dict(sorted(channels.items())),
        "serial_errors": dict(sorted(serial_errors.items())),
        "faults": faults,
    }


def report(path: Path | str, *, as_json: bool) -> str:
    """What ``run`` and ``sim`` print at their end: the summary as JSON, or rendered."""
    log = read_log(path, topics=SUMMARY_TOPICS)
    summary = summary_of(log)
    return json.dumps(summary) if as_json else render(log, summary)


def summarize(path: Path | str) -> dict[str, Any]:
    """The DESIGN.md run summary of the log at ``path``, from the log alone."""
    return summary_of(read_log(path, topics=SUMMARY_TOPICS))


def fmt(value: Any, spec: str = ".3f", unit: str = "") -> str:
    if value is None:
        return "-"
    return f"{value:{spec}}{unit}"


def _wall(ns: int) -> str:
    stamp = datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="microseconds")
    return f"{stamp} ({ns // 1_000_000_000}.{ns % 1_000_000_000:09d})"


def render(log: Log, summary: dict[str, Any], window: Window | None = None) -> str:
    """The readable report: log facts, channels, loop timing, balance, errors, faults."""
    window = window or Window()
    run = log.run
    lines: list[str] = []

    def row(label: str, text: str) -> None:
        lines.append(f"{label + ':':<15}{text}")

    size_kib = log.report.size_bytes / 1024
    status = "finished" if log.notice() is None else "salvaged, see the note on stderr"
    row("log", f"{log.path} ({size_kib:.1f} KiB, {status})")
    if run.get("command_line"):
        row("command", run["command_line"])
    rate = summary["rate_hz"]
    row(
        "run",
        f"clock {run.get('clock', '?')}, controller {run.get('controller', '?')}, "
        f"rate {fmt(rate, 'g', ' Hz')}",
    )
    row("start", _wall(log.start_ns))
    row("end", _wall(log.end_ns))
    if not window.everything:
        row("window", f"{fmt(window.start_s, 'g')} .. {fmt(window.end_s, 'g')} s")
    row("duration", f"{summary['duration_s']:.3f} s, {summary['cycles']} cycles")
    channels = summary["channels"]
    row("messages", f"{sum(channels.values())} on {len(channels)} channels")
    lines.append("channels:")
    width = max((len(t) for t in channels), default=0)
    for topic, count in channels.items():
        times = log.times_s(topic, window)
        span_s = times[-1] - times[0] if times else 0.0
        hz = f"{(count - 1) / span_s:9.2f} Hz" if span_s > 0 else "        - Hz"
        schema = log.schema_names.get(topic, "")
        lines.append(f"  {topic:<{width}} {count:>8} msgs {hz}  : {schema} [jsonschema]")

    loop = log.messages("/loop", window)
    lines.append("loop timing:")
    for name in ("period_us", "compute_us", "io_us"):
        stats = _percentiles([m.get(name) for _, m in loop], positive=name == "period_us")
        lines.append(
            f"  {name:<11} p50 {fmt(stats['p50'], '.1f')}  p99 {fmt(stats['p99'], '.1f')}"
            f"  max {fmt(stats['max'], '.1f')}"
        )
    missed = sum(m.get("missed", 0) for _, m in loop if isinstance(m.get("missed"), int))
    lines.append(f"  overruns    {summary['overruns']}, cycles missed {missed}")

    theta = summary["theta_deg"]
    tau = summary["tau_Nm"]
    lines.append("balance:")
    lines.append(
        f"  theta       initial {fmt(theta['initial'], '.2f')} deg, final "
        f"{fmt(theta['final'], '.2f')} deg, max |theta| {fmt(theta['max_abs'], '.2f')} deg"
    )
    settled = summary["settling_time_s"]
    lines.append(
        "  settling    "
        + (
            f"|theta| < {SETTLED_DEG:g} deg from {settled:.3f} s"
            if settled is not None
            else ("never" if theta["initial"] is not None else "-")
        )
    )
    saturated = tau["saturated_fraction"]
    lines.append(
        f"  tau         max |tau| {fmt(tau['max_abs'], '.3f')} N m, saturated in "
        f"{fmt(None if saturated is None else 100 * saturated, '.1f')} % of cycles"
    )
    lines.append(f"  phi_dot     final {fmt(summary['phi_dot_final_rad_s'], '.3f')} rad/s")
    errors = summary["serial_errors"]
    row("serial errors", ", ".join(f"{r} {n}" for r, n in errors.items()) or "no serial ports")
    faults = summary["faults"]
    row("faults", "none" if not faults else str(len(faults)))
    lines.extend(f"  {f['t_s']:10.3f} s  {f['message']}" for f in faults)
    return "\n".join(lines)
