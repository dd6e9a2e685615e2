"""Issue 22's goals for the control loop against the emulated robot, in real time.

Each is printed beside the noise floor measured in the same run (a bare 100 Hz sleep loop,
the handoff floor of a byte to another process over a pty and back, the system-call floor of
a handshake turn), and where a goal changes the machine, the floor measured under it.

1. A busy machine: a busy loop per core at normal priority beside ``twip-hil run --theta0 20
   --duration 10`` (the emulated robot), without and with ``[loop] realtime = true``.
2. A Pi-class host: the host confined to 1 ms of CPU in every 3 ms (a CPU cgroup) against
   ``twip-hil emulate`` in its own process; skipped, saying why, where no cgroup can be made.
3. Host CPU per cycle (the run's process, loop phase) against the kernel's floor of the
   cycle's handshake turns, as a ratio; logging cost; host turn latency.
4. The ceiling: the highest rate sustained against ``emulate`` beside the wire-limited rate.
5. A gateway: ``probe --write-config`` on ``emulate --gateway``, then ``run --config`` of it.
6. USB adapters: the rate each handshake holds through a 1 ms and a 16 ms latency timer
   (``--fault ...:latency_timer=``), beside what the timer's turns allow.
7. ``replay --verify`` speed of goal 3's log, on one core.

The emulated robot runs in its own process, so the CPU time measured is the host's alone.

    python -m benchmarks loop                  (every goal: about five minutes)
    python -m benchmarks loop --goals 1,5 [--seconds S] [--main-seconds S] [--rates R1,R2,...]
"""

from __future__ import annotations

import argparse
import json
import os
import select
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from itertools import pairwise
from pathlib import Path
from typing import Any

from benchmarks import handoff, machine
from benchmarks.bench_emulator import emulator, stop
from protocols import BITS_PER_BYTE
from twip_hil import budget
from twip_hil.clock import RealClock
from twip_hil.host import config as configuration
from twip_hil.host.loop import Runner
from twip_hil.host.realtime import cut_timer_slack, realtime_requested
from twip_hil.host.run import execute
from twip_hil.record import forked
from twip_hil.record.logread import Log, read_log
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.recorder import Recorder
from twip_hil.record.summary import DRIVE_ROLES, drive_line_bytes_per_cycle, summary_of
from twip_hil.record.verify import verify

IMU_FRAME_RATE_HZ = 1 / 0.0065536  # one 0x31 frame per calculation cycle at the defaults
SUSTAINED = (0.99, 0.01)  # achieved fraction of the target, overrun fraction
ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "twip_hil"]
GOALS = (1, 2, 3, 4, 5, 6, 7)
TRIAL_CYCLES = 100  # a trial runs at least this many cycles, however low its rate


@contextmanager
def logging_cost() -> Iterator[list[float]]:
    """Thread CPU seconds spent in the recorder's writes and events (the taps only append)."""
    spent = [0.0]
    names = ("write", "write_all", "hold", "write_held", "event")
    originals = {name: getattr(Recorder, name) for name in names}

    def timed(method: Any) -> Any:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0 = time.thread_time()
            try:
                return method(*args, **kwargs)
            finally:
                spent[0] += time.thread_time() - t0

        return wrapper

    for name, method in originals.items():
        setattr(Recorder, name, timed(method))
    try:
        yield spent
    finally:
        for name, method in originals.items():
            setattr(Recorder, name, method)


@contextmanager
def loop_phase_cpu() -> Iterator[list[float]]:
    """Process CPU seconds spent in the loop phase alone (``Runner._loop``, set-up and
    shutdown excluded), every thread: [user + system, user, system]. User time is the
    interpreter's, system time the kernel's on the process's behalf (the serial calls)."""
    spent = [0.0, 0.0, 0.0]
    original = Runner._loop

    def timed(runner: Runner) -> None:
        t0 = os.times()
        try:
            original(runner)
        finally:
            t1 = os.times()
            user, system = t1.user - t0.user, t1.system - t0.system
            spent[0] += user + system
            spent[1] += user
            spent[2] += system

    Runner._loop = timed  # type: ignore[method-assign]
    try:
        yield spent
    finally:
        Runner._loop = original  # type: ignore[method-assign]


def device_turns_per_cycle(log: Log, cycles: int) -> dict[str, float]:
    """Device turns a cycle on each drive line (0 for a role the run had not): a chunk read
    after a chunk written, the host's bytes answered. Each is a handoff to the emulator's
    process and back, and costs the host a write, a select and a read."""
    return {
        role: sum(a[1] == "tx" and b[1] == "rx" for a, b in pairwise(log.serial(role)))
        / max(cycles, 1)
        for role in DRIVE_ROLES
    }


def run_metadata(config: configuration.RunConfig) -> RunMetadata:
    """What ``twip-hil run`` records of its configuration, so ``verify`` can re-run the law."""
    settings = config.to_dict()
    return RunMetadata(
        config=settings,
        params=settings["params"],
        weights=settings["weights"],
        controller=config.loop.controller,
        rate_hz=config.loop.rate_hz,
    )


def trial(
    rate_hz: float,
    seconds: float,
    workdir: Path,
    pipeline: bool,
    *,
    emulate_args: tuple[str, ...] = (),
) -> dict[str, Any]:
    """The host in this process against ``twip-hil emulate EMULATE_ARGS`` in its own, for
    ``seconds`` at ``rate_hz``: the summary and the host's figures per cycle."""
    proc, ports = emulator(*emulate_args)
    try:
        config = configuration.load(
            None,
            {
                # A shared machine stalls a process for 100 ms now and then: patient limits
                # keep such a stall from ending the measurement (it shows as overruns).
                "loop": {
                    "rate_hz": rate_hz,
                    "duration_s": seconds,
                    "stale_periods": 20.0,
                },
                "imu": {"port": ports["imu"]},
                "drives": {
                    "left_port": ports["left"],
                    "right_port": ports["right"],
                    "pipeline": pipeline,
                    "cycle_timeout_s": 0.4,
                    "retries": 3,
                },
            },
        )
        log = workdir / f"loop-{len(list(workdir.iterdir()))}.mcap"
        with logging_cost() as logging_s, loop_phase_cpu() as loop_s:
            result = execute(config, RealClock(), ports, log, run_metadata(config))
    finally:
        stop(proc)
    recorded = read_log(result.log_path)
    summary = summary_of(recorded)
    loop = [m for _, m in recorded.messages("/loop")]
    cycles = summary["cycles"] or 1
    per_cycle = drive_line_bytes_per_cycle(recorded, cycles)
    turns = device_turns_per_cycle(recorded, cycles)
    return {
        "log": result.log_path,
        "summary": summary,
        "achieved_hz": summary["rate_hz"] or 0.0,
        "overrun_fraction": summary["overruns"] / cycles,
        "period_p99_us": summary["period_us"]["p99"],
        "bytes_per_cycle": per_cycle,
        "device_turns": max(turns.values()),  # the busiest line's
        "all_turns": sum(turns.values()),
        "drive_wire_limit_hz": config.drives.baud / BITS_PER_BYTE / per_cycle,
        "process_cpu_us": 1e6 * loop_s[0] / cycles,
        "user_cpu_us": 1e6 * loop_s[1] / cycles,
        "system_cpu_us": 1e6 * loop_s[2] / cycles,
        "loop_cpu_us": statistics.median(m["cpu_us"] for m in loop) if loop else float("nan"),
        "io_p50_us": statistics.median(m["io_us"] for m in loop) if loop else float("nan"),
        "wire_us": 1e6 * per_cycle * BITS_PER_BYTE / config.drives.baud,
        "logging_us": 1e6 * logging_s[0] / cycles,
        "messages": sum(recorded.counts.values()) / cycles,
        "gc_in_cycles": sum(m["gc_in_cycle"] for m in loop),
        "wake_late_p99_us": sorted(m["wake_late_us"] for m in loop)[int(0.99 * (len(loop) - 1))]
        if loop
        else float("nan"),
        "fault": result.reason or "",
    }


def noise_floor(rate_hz: float, seconds: float) -> dict[str, float]:
    """A bare loop on the same absolute deadlines and the same sleep, no I/O: what this
    machine's scheduling alone costs a fixed-rate loop (achieved Hz, overrun fraction, and
    how late it wakes)."""
    clock, period = RealClock(), 1.0 / rate_hz
    t0 = clock.now()
    k = cycles = overruns = 0
    late_us = []
    while (now := clock.now()) < t0 + seconds:
        late_us.append((now - (t0 + k * period)) * 1e6)
        cycles += 1
        k += 1
        if now > t0 + k * period:
            overruns += 1
            k = int((now - t0) / period) + 1
        clock.sleep_until(t0 + k * period)
    late_us.sort()
    return {
        "hz": cycles / seconds,
        "overruns": overruns / cycles,
        "late_p50_us": late_us[len(late_us) // 2],
        "late_p99_us": late_us[int(0.99 * (len(late_us) - 1))],
    }


def turn_floor_us(turns: int = 1000, answer_s: float = 0.0003) -> float:
    """Host CPU per handshake turn with no Python around it: one byte written to a pty, a
    select until another process echoes it ``answer_s`` later (the wire's time), the read.
    What the kernel alone charges a turn on this machine, now; a cycle of the documented
    handshake has 16 turns (two transactions of four, on each of two lines), pipelined 8."""
    with handoff.pty_echo(answer_s) as port:
        os.set_blocking(port, False)
        cpu0 = time.thread_time()
        for _ in range(turns):
            os.write(port, b"x")
            select.select([port], [], [], 1.0)
            os.read(port, 64)
        return 1e6 * (time.thread_time() - cpu0) / turns


def verify_speed(log: Path, *, one_core: bool = False) -> tuple[float, float]:
    """(seconds of run per second of ``replay --verify``, the run's seconds); ``one_core``:
    with its checks run one after another, as on a machine of one core."""
    usable_cores = forked.usable_cores
    if one_core:
        forked.usable_cores = lambda: 1
    try:
        t0 = time.perf_counter()
        recorded = read_log(log)
        result = verify(recorded)
        spent = time.perf_counter() - t0
    finally:
        forked.usable_cores = usable_cores
    if result.mismatch is not None:
        raise SystemExit(f"verify found a mismatch: {result.mismatch.line()}")
    return recorded.span_s / spent, recorded.span_s


def sustained(r: dict[str, Any], rate_hz: float) -> bool:
    """Held: >= 99 % of the rate achieved, < 1 % of the cycles overrun, no fault."""
    return (
        r["achieved_hz"] >= SUSTAINED[0] * rate_hz
        and r["overrun_fraction"] < SUSTAINED[1]
        and not r["fault"]
    )


def trial_seconds(rate_hz: float, seconds: float) -> float:
    """At least TRIAL_CYCLES cycles: a percentage of fewer says little."""
    return max(seconds, TRIAL_CYCLES / rate_hz)


def sweep(
    rates: list[float],
    seconds: float,
    workdir: Path,
    pipeline: bool,
    emulate_args: tuple[str, ...] = (),
) -> tuple[float | None, dict[str, Any] | None]:
    """Each rate, lowest first, for ``seconds`` (TRIAL_CYCLES at least), until two in a row
    are not held; (the highest held, its trial). The handoff floor is measured again first:
    a machine's wake-ups change over minutes, and the ceiling is set by this one."""
    handshake = "pipelined requests" if pipeline else "the documented handshake"
    trips_us = handoff.round_trips_us()
    handoff_us = trips_us[len(trips_us) // 2]
    print(f"EPOS transactions with {handshake}; {handoff.describe(trips_us)}")
    print(
        f"{'rate Hz':>8} {'achieved':>9} {'overruns':>9} {'p99 us':>8} {'B/cycle':>8} "
        f"{'drive wire Hz':>14} {'+ handoffs Hz':>14} {'CPU us/cycle':>13} "
        f"{'I/O p50 us':>11} {'of it wire':>11}"
    )
    best: tuple[float | None, dict[str, Any] | None] = (None, None)
    misses = 0
    for rate in sorted(rates):
        r = trial(rate, trial_seconds(rate, seconds), workdir, pipeline, emulate_args=emulate_args)
        held = sustained(r, rate)
        best, misses = ((rate, r), 0) if held else (best, misses + 1)
        handed_hz = 1e6 / (r["wire_us"] + r["device_turns"] * handoff_us)
        print(
            f"{rate:8.0f} {r['achieved_hz']:9.1f} {100 * r['overrun_fraction']:8.1f}% "
            f"{r['period_p99_us']:8.0f} {r['bytes_per_cycle']:8.1f} "
            f"{r['drive_wire_limit_hz']:14.1f} {handed_hz:14.1f} {r['process_cpu_us']:13.0f} "
            f"{r['io_p50_us']:11.0f} {r['wire_us']:11.0f}"
            + (f"  fault: {r['fault']}" if r["fault"] else "")
        )
        if misses == 2:
            break
    return best


# -- the goals --------------------------------------------------------------------------------


def percent(part: float, whole: float) -> str:
    return f"{100 * part / whole:.1f} %" if whole else "n/a"


def floor_line(floor: dict[str, float], what: str) -> str:
    return (
        f"noise floor, {what}: {floor['hz']:.1f} Hz achieved, {100 * floor['overruns']:.1f} % "
        f"overruns, wakes late p50 {floor['late_p50_us']:.0f} us p99 {floor['late_p99_us']:.0f} us"
    )


def cli_run(
    args: list[str], workdir: Path, *, cgroup: machine.Cgroup | None = None, limit_s: float = 120
) -> tuple[dict[str, Any] | None, list[str], Path]:
    """``twip-hil run ARGS --json`` as a user runs it (its own process, ``cgroup`` joined at
    once): its summary (None if it printed none), its stderr lines, its log."""
    log = workdir / f"cli-{len(list(workdir.iterdir()))}.mcap"
    proc = subprocess.Popen(
        [*CLI, "run", *args, "--json", "--log", str(log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    if cgroup is not None:
        cgroup.add(proc.pid)
    out, err = proc.communicate(timeout=limit_s)
    summary = json.loads(out) if out.strip() else None
    return summary, err.splitlines(), log


def run_line(summary: dict[str, Any] | None, expected: int, errors: list[str], log: Path) -> str:
    """Cycles of those asked, overruns, serial I/O p50: one line of a CLI run."""
    if summary is None:
        return f"no summary: {' '.join(errors[-1:]) or 'the run printed nothing'}"
    cycles, overruns = summary["cycles"], summary["overruns"]
    loop = [m for _, m in read_log(log, topics=frozenset({"/loop"})).messages("/loop")]
    io_ms = statistics.median(m["io_us"] for m in loop) / 1000 if loop else float("nan")
    faults = "; ".join(f["message"] for f in summary["faults"])
    return (
        f"{cycles} of {expected} cycles ({percent(cycles, expected)}), {overruns} overruns "
        f"({percent(overruns, cycles)}), serial I/O p50 {io_ms:.2f} ms"
        + (f", fault: {faults}" if faults else "")
    )


def goal_busy(workdir: Path, seconds: float) -> None:
    """Goal 1: a busy loop per core at normal priority beside ``run --theta0 20``."""
    duration_s = 10.0
    cores = os.cpu_count() or 1
    print(
        f"-- goal 1, a busy machine: {cores} busy loops at normal priority (one per core) beside "
        f"`twip-hil run --theta0 20 --duration {duration_s:g}` (the emulated robot)"
    )
    realtime = workdir / "realtime.toml"
    realtime.write_text("[loop]\nrealtime = true\n")
    with machine.busy_loops(cores):
        print(floor_line(noise_floor(100.0, seconds), "a bare 100 Hz sleep loop beside them"))
        # What realtime can raise and what it cannot: each handshake turn is such a handoff,
        # and the pty's own work between the two processes (the kernel's flush of its
        # buffer, in a worker thread at normal priority) stays behind the busy loops.
        print(handoff.describe(handoff.round_trips_us(1000), " beside them"))
        with realtime_requested(pin=False) as refused:  # the forked echo inherits it
            where = " beside them, both ends SCHED_FIFO"
            print(
                f"handoff floor{where}: refused ({'; '.join(refused)})"
                if refused
                else handoff.describe(handoff.round_trips_us(1000), where)
            )
        for label, extra, goal in (
            ("without realtime", [], ">= 99 % of cycles, < 5 % overruns"),
            ("[loop] realtime = true", ["--config", str(realtime)], ">= 99.5 %, < 1 %"),
        ):
            summary, errors, log = cli_run(
                ["--theta0", "20", "--duration", f"{duration_s:g}", *extra], workdir
            )
            refused = [e.split("warning: ", 1)[-1] for e in errors if "realtime:" in e]
            granted = (
                f" ({'; '.join(refused)})"
                if refused
                else " (granted: SCHED_FIFO, mlockall, a CPU, for the loop and the devices)"
                if extra
                else ""
            )
            print(f"{label}{granted}: {run_line(summary, int(100 * duration_s), errors, log)}")
            print(f"  goal: {goal}")


def emulated_ports_config(workdir: Path, ports: dict[str, str], **loop: Any) -> Path:
    """A ``run --config`` file for the ports ``emulate`` printed (``loop``: [loop] keys)."""
    path = workdir / f"ports-{len(list(workdir.iterdir()))}.toml"
    lines = ["[loop]", *(f"{k} = {configuration.toml_value(v)}" for k, v in loop.items())]
    lines += ["[imu]", f"port = {configuration.toml_value(ports['imu'])}", "[drives]"]
    lines += [
        f"{role}_port = {configuration.toml_value(ports[role])}" for role in ("left", "right")
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def goal_confined(workdir: Path, seconds: float) -> None:
    """Goal 2: the host in a CPU cgroup of 1 ms every 3 ms against ``emulate``."""
    duration_s = 10.0
    print(
        "-- goal 2, a Pi-class host: the host confined to 1 ms of CPU in every 3 ms (a CPU "
        f"cgroup) against `twip-hil emulate` in its own process, {duration_s:g} s at 100 Hz"
    )
    try:
        with machine.cpu_cgroup(quota_us=1000, period_us=3000) as group:
            print(f"cgroup {group.path}: {group.setting}")
            code = (
                "import json; from benchmarks.bench_loop import cut_timer_slack, noise_floor; "
                "cut_timer_slack(); "
                f"print(json.dumps(noise_floor(100.0, {seconds!r})))"
            )
            floor_proc = subprocess.Popen(
                [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT
            )
            group.add(floor_proc.pid)
            out, _ = floor_proc.communicate(timeout=60 + seconds)
            print(floor_line(json.loads(out), "a bare 100 Hz sleep loop confined alike"))
            proc, ports = emulator()
            try:
                config = emulated_ports_config(workdir, ports)
                summary, errors, log = cli_run(
                    ["--config", str(config), "--duration", f"{duration_s:g}"],
                    workdir,
                    cgroup=group,
                )
            finally:
                stop(proc)
            print(f"confined: {run_line(summary, int(100 * duration_s), errors, log)}")
            print("  goal: >= 99.5 % of cycles, < 1 % overruns")
    except machine.Unavailable as exc:
        print(f"skipped: no CPU cgroup can be made here: {exc}")


def goal_host_cpu(r: dict[str, Any], seconds: float) -> None:
    """Goal 3: the main run's host CPU per cycle against the kernel floor of its turns,
    measured right before the run and again right after it: on a virtual machine the floor
    moves threefold with how idle the CPUs are (a wake from idle is charged to the woken
    thread), and the run is compared with the mean of the two."""
    floor_before_us, floor_after_us = r["floor_before_us"], turn_floor_us()
    floor_turn_us = (floor_before_us + floor_after_us) / 2
    s = r["summary"]
    print(
        f"-- goal 3, host CPU per cycle against the kernel's floor: {seconds:g} s at 100 Hz, "
        "the documented handshake, against `twip-hil emulate` in its own process"
    )
    print(
        f"achieved {r['achieved_hz']:.2f} Hz, {100 * r['overrun_fraction']:.2f} % overruns, "
        f"{s['cycles']} cycles" + (f", fault: {r['fault']}" if r["fault"] else "")
    )
    floor_us = r["all_turns"] * floor_turn_us
    print(
        f"host CPU per cycle in the loop phase: {r['process_cpu_us']:.0f} us (the process: "
        f"{r['user_cpu_us']:.0f} us user, {r['system_cpu_us']:.0f} us system), "
        f"{r['loop_cpu_us']:.0f} us (the loop's thread, median of /loop cpu_us)"
    )
    print(
        f"kernel floor: {r['all_turns']:.1f} handshake turns a cycle on the drive lines (a read "
        f"after a write, from the log) x {floor_turn_us:.1f} us (the system-call floor "
        f"{floor_before_us:.1f} us before the run, {floor_after_us:.1f} us after) = "
        f"{floor_us:.0f} us"
    )
    print(
        f"host CPU / floor = {r['process_cpu_us'] / floor_us:.1f} x  (goal: <= 2 x)"
        if floor_us
        else "no turns in the log"
    )
    turn = s["host_turn_latency_us"]
    print(
        f"host turn latency (last byte read to next byte written): p50 {turn['p50']:.1f} "
        f"us, p99 {turn['p99']:.1f} us, max {turn['max']:.1f} us"
    )
    print(
        f"logging: {r['messages']:.1f} messages per cycle, {r['logging_us']:.0f} us per "
        f"cycle; garbage collections inside a cycle: {r['gc_in_cycles']}"
    )


def goal_ceiling(rates: list[float], seconds: float, workdir: Path) -> None:
    """Goal 4: the highest rate held against ``emulate``, beside the wire-limited rate."""
    print("-- goal 4, the ceiling against `twip-hil emulate` in its own process")
    for pipeline in (False, True):
        rate, r = sweep(rates, seconds, workdir, pipeline)
        if r is None:
            print("highest rate held (>= 99 % achieved, < 1 % overruns): none of those tried")
            continue
        wire = r["drive_wire_limit_hz"]
        print(
            f"highest rate held (>= 99 % achieved, < 1 % overruns): {rate:g} Hz = "
            f"{rate / wire:.2f} x the drive line's wire-limited rate ({wire:.0f} Hz: "
            f"{r['bytes_per_cycle']:.1f} bytes a cycle), {rate / IMU_FRAME_RATE_HZ:.2f} x the "
            "IMU's sample rate" + ("  (goal: >= 0.8 x)" if not pipeline else "")
        )


def goal_gateway(workdir: Path, seconds: float) -> None:
    """Goal 5: what ``probe --write-config`` writes for a gateway, and ``run`` of it."""
    duration_s = max(10.0, seconds)
    print(
        "-- goal 5, a gateway: `twip-hil probe --write-config` on `twip-hil emulate --gateway`, "
        f"then `twip-hil run --config` of the file, {duration_s:g} s"
    )
    proc, ports = emulator("--gateway")
    try:
        config = workdir / "gateway.toml"
        asked = [ports["imu"], ports["drives"], "--nodes", "1-2", "--write-config", str(config)]
        probed = subprocess.run(
            [*CLI, "probe", *asked], capture_output=True, text=True, cwd=ROOT, timeout=60
        )
        if probed.returncode != 0:
            print(f"probe failed: {probed.stderr.strip()}")
            return
        print(probed.stdout.strip().splitlines()[1])
        written = configuration.load(config)
        for line in config.read_text().splitlines():
            if line.startswith("# ") and "written by" not in line:
                print(f"  {line}")
        print(
            f"written: [loop] rate_hz = {written.loop.rate_hz:g}, "
            f"[drives] pipeline = {str(written.drives.pipeline).lower()}"
        )
        summary, errors, log = cli_run(
            ["--config", str(config), "--duration", f"{duration_s:g}"], workdir
        )
    finally:
        stop(proc)
    expected = int(written.loop.rate_hz * duration_s)
    print(f"run --config: {run_line(summary, expected, errors, log)}")
    if summary is not None and summary["rate_warning"]:
        print(f"  rate warning: {summary['rate_warning']}")
    print("  goal: >= 99 % of cycles, < 1 % overruns")


def goal_adapters(workdir: Path, seconds: float) -> None:
    """Goal 6: each handshake through a 1 ms and a 16 ms latency timer."""
    print(
        "-- goal 6, USB adapters: every line of `twip-hil emulate` through an adapter's latency "
        "timer (--fault imu:latency_timer=T --fault drives:latency_timer=T)"
    )
    nominal_s = budget.NOMINAL_TURN_S
    for timer_ms in (1, 16):
        timer_s = timer_ms / 1000
        rates = budget.line_rates(
            gateway=False, baud=115200, latency_timer_s=timer_s, allowance_s=nominal_s
        )
        for pipeline in (False, True):
            turns = budget.cycle_turns(gateway=False, pipelined=pipeline)
            least_s = budget.cycle_s(turns, 115200, latency_timer_s=timer_s)
            nominal_io_s = budget.cycle_s(
                turns, 115200, latency_timer_s=timer_s, allowance_s=nominal_s
            )
            budgeted = budget.round_down_hz(rates.held_hz(pipeline))
            handshake = "pipelined" if pipeline else "documented handshake"
            print(
                f"{timer_ms} ms timer, {handshake}: {len(turns)} turns a cycle, at least "
                f"{1000 * least_s:.0f} ms of I/O ({1 / least_s:.1f} Hz at most), "
                f"{1000 * nominal_io_s:.0f} ms with {1000 * nominal_s:g} ms a turn beyond the "
                f"wire: {budgeted:g} Hz budgeted ({100 * budget.IO_SHARE:.0f} % of the period)"
            )
            tries = sorted({budgeted, budget.round_down_hz(0.95 / nominal_io_s)})
            faults = ("--fault", f"imu:latency_timer={timer_ms}ms")
            faults += ("--fault", f"drives:latency_timer={timer_ms}ms")
            held, _ = sweep(tries, seconds, workdir, pipeline, emulate_args=faults)
            print(f"  holds: {f'{held:g} Hz' if held else 'none of those tried'}")


def goal_verify(log: Path, seconds: float) -> None:
    """Goal 7: ``replay --verify`` of the main run's log on one core."""
    print(
        f"-- goal 7, replay --verify of a {seconds:g} s real-time log (goal 3's run: 100 Hz "
        "against `twip-hil emulate`)"
    )
    speed, _ = verify_speed(log)
    serial_speed, _ = verify_speed(log, one_core=True)
    print(
        f"{serial_speed:.1f} x real time with its checks on one core ({speed:.1f} x on "
        f"{forked.usable_cores()} cores)  (goal: >= 100 x on one core)"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--goals", default=",".join(map(str, GOALS)), help="which, e.g. 1,5 [all: 1-7]"
    )
    parser.add_argument("--seconds", type=float, default=3.0, help="each trial rate [3]")
    parser.add_argument(
        "--rates",
        default="100,125,150,175,185,200,225",
        help="goal 4: lowest first, until two in a row fail",
    )
    parser.add_argument(
        "--main-seconds", type=float, help="goal 3's run at 100 Hz [60 with goal 7, else 20]"
    )
    args = parser.parse_args(argv)
    try:
        goals = {int(g) for g in args.goals.split(",")}
        rates = [float(r) for r in args.rates.split(",")]
    except ValueError:
        parser.error("--goals and --rates take numbers separated by commas")
    if not goals <= set(GOALS):
        parser.error(f"--goals: from {', '.join(map(str, GOALS))}")
    main_seconds = args.main_seconds or (60.0 if 7 in goals else 20.0)
    print(
        "control loop vs the emulated robot, real time: issue 22's goals "
        f"{', '.join(map(str, sorted(goals)))}, each beside this run's noise floor"
    )
    cut_timer_slack()  # as the loop's thread runs, for a comparable noise floor
    print(floor_line(noise_floor(100.0, min(args.seconds * 2, 10.0)), "a bare 100 Hz sleep loop"))
    print(handoff.describe(handoff.round_trips_us()))
    floor_turn_us = turn_floor_us()
    print(
        f"system-call floor of a handshake turn (pty write, select, read; no Python): "
        f"{floor_turn_us:.1f} us host CPU"
    )
    main_run: dict[str, Any] = {}

    def host_run(tmp: Path) -> dict[str, Any]:
        """Goal 3's run, made once for goals 3 and 7."""
        if not main_run:
            floor_before_us = turn_floor_us()
            main_run.update(trial(100.0, main_seconds, tmp, pipeline=False))
            main_run["floor_before_us"] = floor_before_us
        return main_run

    steps: dict[int, Callable[[Path], None]] = {
        1: lambda tmp: goal_busy(tmp, args.seconds),
        2: lambda tmp: goal_confined(tmp, args.seconds),
        3: lambda tmp: goal_host_cpu(host_run(tmp), main_seconds),
        4: lambda tmp: goal_ceiling(rates, args.seconds, tmp),
        5: lambda tmp: goal_gateway(tmp, args.seconds),
        6: lambda tmp: goal_adapters(tmp, args.seconds),
        7: lambda tmp: goal_verify(host_run(tmp)["log"], main_seconds),
    }
    with tempfile.TemporaryDirectory() as tmp:
        for goal in sorted(goals):
            steps[goal](Path(tmp))
    print(f"IMU 0x31 stream at the default calculation cycle: {IMU_FRAME_RATE_HZ:.1f} frames/s")


if __name__ == "__main__":
    main()
