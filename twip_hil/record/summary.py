"""The run summary (docs/replay.md) of a log, and its readable rendering.

Time axis: ``t_s`` is seconds from the log start, the earliest message's log_time.

Run summary (docs/replay.md), derived as follows:
- ``cycles``: /loop messages (one per control cycle); /control messages if there is no /loop.
- ``target_rate_hz``: the configured rate (``rate_hz`` of the twip-hil.run metadata), null
  if the log does not say.
- ``duration_s``: last cycle time - first cycle time + 1 / target_rate_hz (the last cycle
  lasts one period; without a target, one mean period), so N on-time cycles give N periods;
  0 without cycles.
- ``rate_hz``: the achieved rate, cycles / duration_s (null without cycles).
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
- ``host_turn_latency_us`` (an addition to the contract): p50, p99, max over the drive lines
  of the time from a chunk read to the host's next write on that line, the turn the host
  owes a handshake; from the raw serial timing, null on a simulated clock (no real time).
- ``rate_warning`` (an addition): null, or one line when the run achieved less than 99 % of
  its target or overran in more than 1 % of its cycles, with the likeliest cause in /loop
  (and, when the I/O is to blame, how much of it the busiest drive line's bytes need on the
  wire at the configured baud: the rest is the devices' and the host's turns).
- ``dry_run`` (an addition): the run read and computed but never enabled a drive nor
  wrote a setpoint.
- ``drives_end`` (logs of ``run``, whose shutdown writes them): per drive role, from the last
  /events message of category ``drive_end/<role>``: ``state`` "disabled" (its statusword read back
  shows the power stage off) or "unreachable"; ``setpoint_mA``, the current setpoint it may
  hold (0 once the zero was acknowledged; the last one it acknowledged for an unreachable
  drive; null if none was ever known); ``t_s``, when the shutdown settled it.
With ``--start``/``--end`` every figure covers only the messages inside the window.
"""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from protocols import BITS_PER_BYTE
from twip_hil import budget
from twip_hil.record.logread import Log, Progress, Window, read_log
from twip_hil.record.messages import DRIVE_END, event_category, read_drive_end

SETTLED_DEG = 2.0
DRIVE_ROLES = ("left", "right", "drives")
SUMMARY_TOPICS = frozenset(
    {"/control", "/loop", "/events"}
    | {f"/serial/{role}/{d}" for role in DRIVE_ROLES for d in ("rx", "tx")}
)
RATE_SHORTFALL = 0.99  # below this fraction of the target rate, the run says why
OVERRUN_LIMIT = 0.01  # above this fraction of overrunning cycles, too
LATE_WAKE_US = 1000.0  # a cycle that starts this late after an on-time one: a machine stall
USUAL_SHARE = 0.8  # a median I/O or CPU time this share of the period: the rate is too high
LONG_IO = 1.5  # a cycle's serial I/O this many times the median: a stall set off its overrun
SLOW_CONTROLLER_SHARE = 0.5  # a controller's usual step this share of the period: named
CAUSE_MIN_CYCLES = 20  # fewer cycles have no usual one to judge a cause by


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


def summary_of(log: Log, window: Window | None = None) -> dict[str, Any]:
    """The run summary (module docstring) of ``log``, over ``window`` if given."""
    window = window or Window()
    control = log.messages("/control", window)
    loop = log.messages("/loop", window)
    events = log.messages("/events", window)
    cycle_times = [t for t, _ in (loop or control)]
    cycles = len(cycle_times)
    span_s = cycle_times[-1] - cycle_times[0] if cycles else 0.0
    target_hz = log.run.rate_hz
    period_s = 1.0 / target_hz if target_hz else (span_s / (cycles - 1) if cycles > 1 else 0.0)
    duration_s = span_s + (period_s if cycles else 0.0)
    rate_hz = cycles / duration_s if duration_s > 0 else None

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
    drives_end: dict[str, dict[str, Any]] = {}
    for t, m in events:
        name, text = event_category(m)
        if name.startswith("serial_error/"):
            role = name.removeprefix("serial_error/")
            serial_errors[role] = serial_errors.get(role, 0) + 1
        elif name == "fault":
            faults.append({"t_s": _round_s(t), "message": text})
        elif name.startswith(DRIVE_END):
            end = read_drive_end(text)
            drives_end[name.removeprefix(DRIVE_END)] = end | {"t_s": _round_s(t)}

    overruns = sum(1 for _, m in loop if m.get("overrun") is True)
    summary = {
        "duration_s": _round_s(duration_s),
        "cycles": cycles,
        "rate_hz": rate_hz,
        "target_rate_hz": target_hz,
        "period_us": _percentiles(field_of(loop, "period_us"), positive=True),
        "overruns": overruns,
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
        "host_turn_latency_us": host_turn_latency_us(log, window),
        "rate_warning": rate_warning(
            loop,
            rate_hz,
            target_hz,
            overruns,
            wire=drive_wire(log, cycles, window),
            controller=log.run.controller,
            pipelined=log.run.config_value("drives", "pipeline"),
        ),
        "dry_run": log.run.dry_run is True,
    }
    if drives_end:
        summary["drives_end"] = dict(sorted(drives_end.items()))
    return summary


def drive_line_bytes_per_cycle(log: Log, cycles: int, window: Window | None = None) -> float:
    """Bytes both ways on the busiest drive line per control cycle, from the raw taps (0 with
    no cycles or no drive traffic)."""
    window = window or Window()
    busiest = max(
        (
            sum(len(chunk) for _, _, t_s, chunk in log.serial(role) if window.contains(t_s))
            for role in DRIVE_ROLES
        ),
        default=0,
    )
    return busiest / cycles if cycles else 0.0


def drive_wire(log: Log, cycles: int, window: Window | None = None) -> tuple[float, int] | None:
    """(microseconds a cycle the busiest drive line's bytes take on the wire, its baud), or
    None where the log does not give the baud. The handshake's bytes go one way at a time,
    so each costs its wire time in a cycle's I/O."""
    baud = log.run.config_value("drives", "baud")
    if type(baud) is not int or baud <= 0:
        return None
    return 1e6 * drive_line_bytes_per_cycle(log, cycles, window) * BITS_PER_BYTE / baud, baud


def host_turn_latency_us(log: Log, window: Window | None = None) -> dict[str, float | None]:
    """p50, p99, max of the host's turns on the drive lines: from a chunk read to the next
    chunk written on that line (a write after a write is no turn: the host waited for
    nothing). Null figures on a simulated clock, where no real time passes in a cycle."""
    turns: list[float] = []
    if log.run.clock != "sim":
        window = window or Window()
        for role in DRIVE_ROLES:
            last_rx_s = None
            for _, direction, t_s, _ in log.serial(role):
                if direction == "rx":
                    last_rx_s = t_s
                    continue
                if last_rx_s is not None and window.contains(t_s):
                    turns.append((t_s - last_rx_s) * 1e6)
                last_rx_s = None
    return _percentiles(turns)


def rate_warning(
    loop: list[tuple[float, Any]],
    rate_hz: float | None,
    target_hz: float | None,
    overruns: int,
    *,
    wire: tuple[float, int] | None = None,
    controller: str | None = None,
    pipelined: bool | None = None,
) -> str | None:
    """One line when the run fell short of its rate or overran too often, or its controller
    (named by its SPEC, ``controller``) usually took half the period or more, with the
    likeliest cause in the /loop timing; ``wire`` (``drive_wire``) tells an I/O time the wire
    needs (too low a baud for the rate) from one the devices' or the host's turns make long;
    either way it names the rate at which that I/O would hold, and ``[drives] pipeline``
    where the run did not pipeline (``pipelined`` False).

    Below CAUSE_MIN_CYCLES cycles no cause is named: a run that a fault ended in its first
    cycles, which were its retries, has no usual cycle. A cycle's usual (median) serial I/O
    or CPU time that fills most of the period is a rate
    too high for the wire, the devices or the host. Otherwise the overrunning cycles are
    outliers, and each is put down to what made it long: it woke late after an on-time cycle
    (the machine stalled the loop), or its serial I/O took twice the usual or more (the
    machine or the devices stalled the exchange).
    """
    cycles = len(loop)
    if not cycles or not target_hz or rate_hz is None:
        return None
    short = rate_hz < RATE_SHORTFALL * target_hz
    overran = overruns > OVERRUN_LIMIT * cycles
    period_us = 1e6 / target_hz
    compute = _percentiles([m.get("compute_us") for _, m in loop])["p50"] or 0.0
    slow = cycles >= CAUSE_MIN_CYCLES and compute >= SLOW_CONTROLLER_SHARE * period_us
    if not (short or overran or slow):
        return None
    if slow:  # whatever else the cycle spends, this share is the user's code
        name = f"controller {controller}" if controller else "the controller"
        return (
            f"{name} takes {compute / 1000:.2f} ms a cycle (p50) of the "
            f"{period_us / 1000:.2f} ms period: lower --rate or make it faster"
        )
    io = _percentiles([m.get("io_us") for _, m in loop])["p50"] or 0.0
    cpu = _percentiles([m.get("cpu_us") for _, m in loop])["p50"] or 0.0
    what = []
    if short:
        what.append(f"achieved {rate_hz:.1f} Hz of {target_hz:g} Hz")
    if overran:
        what.append(f"{overruns} of {cycles} cycles overran ({100 * overruns / cycles:.1f} %)")
    if cycles < CAUSE_MIN_CYCLES:  # a run cut short by a fault: its few cycles say nothing
        return "; ".join(what) + f": too few cycles ({cycles}) to tell why"
    if io >= USUAL_SHARE * period_us or cpu >= USUAL_SHARE * period_us:
        if io >= cpu:
            cause = f"serial I/O takes {io / 1000:.2f} ms of the {period_us / 1000:.2f} ms period"
            if wire is None:
                cause += " (the wire or the devices are too slow for this rate)"
            elif wire[0] >= USUAL_SHARE * period_us:
                cause += (
                    f", {wire[0] / 1000:.2f} ms of it the busiest drive line's bytes on the "
                    f"wire at {wire[1]} baud (too low a baud for this rate)"
                )
            else:
                cause += (
                    f", only {wire[0] / 1000:.2f} ms of it the busiest drive line's bytes on "
                    f"the wire at {wire[1]} baud (the devices answer slowly, or this machine "
                    "wakes them or the host late)"
                )
            cause += f"; the line holds about {budget.held_rate_hz(io / 1e6):.0f} Hz"
            if pipelined is False:
                cause += " (more with [drives] pipeline = true: two turns fewer a transaction)"
        else:
            cause = f"the host's own CPU time is {cpu / 1000:.2f} ms a cycle"
        return "; ".join(what) + f": likeliest cause, {cause}"
    return "; ".join(what) + f": {_outliers(loop, io, period_us)}"


def _outliers(loop: list[tuple[float, Any]], io_p50_us: float, period_us: float) -> str:
    """What set off the overruns of a run whose usual cycle fits its period: each episode
    (overrunning cycles in a row; the cycles after the first start late because it ended
    late) is put down to its first cycle, which woke late (the machine stalled the loop
    before it), or waited half as long again as usual on serial I/O or longer (the machine
    or the devices stalled the exchange), or neither."""
    woke_late, long_io, other = [], [], 0
    previous_overran = False
    for _, m in loop:
        overran = bool(m.get("overrun"))
        if overran and not previous_overran:
            late, io = m.get("wake_late_us"), m.get("io_us")
            if _finite([late]) and late > LATE_WAKE_US:
                woke_late.append(late)
            elif _finite([io]) and io >= LONG_IO * io_p50_us:
                long_io.append(io)
            else:
                other += 1
        previous_overran = overran
    episodes = len(woke_late) + len(long_io) + other
    text = (
        f"the usual cycle fits (serial I/O p50 {io_p50_us / 1000:.2f} ms of the "
        f"{period_us / 1000:.2f} ms period), the overruns come in {episodes} episode(s)"
    )
    causes = sorted(
        [
            (
                len(long_io),
                f"{len(long_io)} began with serial I/O of up to "
                f"{max(long_io, default=0) / 1000:.1f} ms (the machine or the devices stalled)",
            ),
            (
                len(woke_late),
                f"{len(woke_late)} with a cycle that woke up to "
                f"{max(woke_late, default=0) / 1000:.1f} ms late (the machine stalled the loop)",
            ),
            (other, f"{other} with neither"),
        ],
        key=lambda c: c[0],
        reverse=True,
    )
    return text + ": " + ", ".join(c for n, c in causes if n)


def report(path: Path | str, *, as_json: bool) -> str:
    """What ``run`` and ``sim`` print at their end: the summary as JSON, or rendered."""
    return report_and_warning(path, as_json=as_json)[0]


def report_and_warning(
    path: Path | str, *, as_json: bool, failed: bool = False, progress: Progress | None = None
) -> tuple[str, str | None]:
    """``report``, and the summary's ``rate_warning`` for stderr. None there beside a failure
    that ended the run before it had CAUSE_MIN_CYCLES cycles: those few cycles were mostly
    the failing one's retries, and the failure itself says why (the summary keeps it).
    ``progress``: as for ``read_log``."""
    log = read_log(path, topics=SUMMARY_TOPICS, progress=progress)
    summary = summary_of(log)
    text = json.dumps(summary) if as_json else render(log, summary)
    if failed and summary["cycles"] < CAUSE_MIN_CYCLES:
        return text, None
    return text, summary["rate_warning"]


def summarize(path: Path | str) -> dict[str, Any]:
    """The run summary (docs/replay.md) of the log at ``path``, from the log alone."""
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
    return "\n".join(
        [
            *_facts(log, summary, window),
            *_channels(log, summary, window),
            *_loop_timing(log, summary, window),
            *_balance(summary),
            *_ends(summary),
        ]
    )


def _row(label: str, text: str) -> str:
    return f"{label + ':':<15}{text}"


def _facts(log: Log, summary: dict[str, Any], window: Window) -> list[str]:
    """The log, the command, the run's clock, controller and rate, its span."""
    run = log.run
    size_kib = log.report.size_bytes / 1024
    status = "finished" if log.notice() is None else "salvaged, see the note on stderr"
    lines = [_row("log", f"{log.path} ({size_kib:.1f} KiB, {status})")]
    if run.command_line:
        lines.append(_row("command", run.command_line))
    lines.append(
        _row(
            "run",
            f"clock {run.clock or '?'}, controller {run.controller or '?'}, "
            f"rate {fmt(summary['rate_hz'], '.2f', ' Hz')} achieved of "
            f"{fmt(summary['target_rate_hz'], 'g', ' Hz')} asked",
        )
    )
    if summary["dry_run"]:
        lines.append(_row("dry run", "no drive was enabled, no setpoint written"))
    lines += [_row("start", _wall(log.start_ns)), _row("end", _wall(log.end_ns))]
    if not window.everything:
        lines.append(_row("window", f"{fmt(window.start_s, 'g')} .. {fmt(window.end_s, 'g')} s"))
    lines.append(_row("duration", f"{summary['duration_s']:.3f} s, {summary['cycles']} cycles"))
    return lines


def _channels(log: Log, summary: dict[str, Any], window: Window) -> list[str]:
    """Messages per topic, their rate and schema."""
    channels = summary["channels"]
    lines = [_row("messages", f"{sum(channels.values())} on {len(channels)} channels")]
    lines.append("channels:")
    width = max((len(t) for t in channels), default=0)
    for topic, count in channels.items():
        times = log.times_s(topic, window)
        span_s = times[-1] - times[0] if times else 0.0
        hz = f"{(count - 1) / span_s:9.2f} Hz" if span_s > 0 else "        - Hz"
        schema = log.schema_names.get(topic, "")
        lines.append(f"  {topic:<{width}} {count:>8} msgs {hz}  : {schema} [jsonschema]")
    return lines


def _loop_timing(log: Log, summary: dict[str, Any], window: Window) -> list[str]:
    """/loop's figures, the host's turn, the rate warning."""
    loop = log.messages("/loop", window)
    lines = ["loop timing:"]
    for name in ("period_us", "compute_us", "io_us", "cpu_us", "wake_late_us"):
        stats = _percentiles([m.get(name) for _, m in loop], positive=name == "period_us")
        lines.append(
            f"  {name:<12} p50 {fmt(stats['p50'], '.1f')}  p99 {fmt(stats['p99'], '.1f')}"
            f"  max {fmt(stats['max'], '.1f')}"
        )
    missed = sum(m.get("missed", 0) for _, m in loop if isinstance(m.get("missed"), int))
    lines.append(f"  overruns     {summary['overruns']}, cycles missed {missed}")
    turn = summary["host_turn_latency_us"]
    lines.append(
        f"  host turn    p50 {fmt(turn['p50'], '.1f')}  p99 {fmt(turn['p99'], '.1f')}"
        f"  max {fmt(turn['max'], '.1f')} us (last byte read to next byte written)"
    )
    if summary["rate_warning"]:
        lines.append(f"  warning      {summary['rate_warning']}")
    return lines


def _balance(summary: dict[str, Any]) -> list[str]:
    """Inclination, settling, torque and wheel speed."""
    theta = summary["theta_deg"]
    tau = summary["tau_Nm"]
    settled = summary["settling_time_s"]
    if settled is not None:
        settling = f"|theta| < {SETTLED_DEG:g} deg from {settled:.3f} s"
    else:
        settling = "never" if theta["initial"] is not None else "-"
    saturated = tau["saturated_fraction"]
    return [
        "balance:",
        f"  theta       initial {fmt(theta['initial'], '.2f')} deg, final "
        f"{fmt(theta['final'], '.2f')} deg, max |theta| {fmt(theta['max_abs'], '.2f')} deg",
        f"  settling    {settling}",
        f"  tau         max |tau| {fmt(tau['max_abs'], '.3f')} N m, saturated in "
        f"{fmt(None if saturated is None else 100 * saturated, '.1f')} % of cycles",
        f"  phi_dot     final {fmt(summary['phi_dot_final_rad_s'], '.3f')} rad/s",
    ]


def _ends(summary: dict[str, Any]) -> list[str]:
    """Serial errors, how the drives were left, the faults."""
    errors = summary["serial_errors"]
    lines = [
        _row("serial errors", ", ".join(f"{r} {n}" for r, n in errors.items()) or "no serial ports")
    ]
    ends = summary.get("drives_end", {})
    if ends:
        states = (
            f"{role} {end['state']} ({fmt(end['setpoint_mA'], 'd', ' mA')})"
            for role, end in ends.items()
        )
        lines.append(_row("drives end", ", ".join(states)))
    faults = summary["faults"]
    lines.append(_row("faults", "none" if not faults else str(len(faults))))
    lines.extend(f"  {f['t_s']:10.3f} s  {f['message']}" for f in faults)
    return lines
