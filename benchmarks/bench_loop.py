"""The control loop against the emulated robot in real time, beside this machine's noise
floor: the host's CPU time per cycle and turn latency, the logging cost, the highest rate
sustained beside the rate the wires allow (and the wires with this machine's wake-ups: each
device turn of the handshake is a handoff between the host's process and the emulator's, two
wake-ups that only a CPU kept spinning avoids), and how fast ``replay --verify`` reads the log.

The emulated robot runs in its own process (``twip-hil emulate``), so the CPU time measured
here is the host side alone: drivers, codecs, controller and recorder.

    python -m benchmarks loop    (or: python -m benchmarks.bench_loop [--seconds S]
                                     [--rates 100,150,...] [--main-seconds S])
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from itertools import pairwise
from pathlib import Path
from typing import Any

from benchmarks import handoff
from protocols import BITS_PER_BYTE
from twip_hil.clock import RealClock
from twip_hil.host import config as configuration
from twip_hil.host.loop import Runner
from twip_hil.host.realtime import cut_timer_slack
from twip_hil.host.run import execute
from twip_hil.record import forked
from twip_hil.record.logread import Log, read_log
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.recorder import Recorder
from twip_hil.record.summary import DRIVE_ROLES, drive_line_bytes_per_cycle, summary_of
from twip_hil.record.verify import verify

IMU_FRAME_RATE_HZ = 1 / 0.0065536  # one 0x31 frame per calculation cycle at the defaults
SUSTAINED = (0.99, 0.01)  # achieved fraction of the target, overrun fraction


def emulator(realtime: bool = False) -> tuple[subprocess.Popen[str], dict[str, str]]:
    """``twip-hil emulate`` in its own process (with ``--realtime`` where the loop is too,
    as ``run`` starts its emulated robot under ``[loop] realtime``)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "twip_hil", "emulate", *(["--realtime"] if realtime else [])],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    return proc, json.loads(proc.stdout.readline())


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


def device_turns_per_cycle(log: Log, cycles: int) -> float:
    """Device turns a cycle on the busiest drive line: a chunk read after a chunk written, the
    host's bytes answered. Each is a handoff to the emulator's process and back."""
    busiest = max(
        (
            sum(a[1] == "tx" and b[1] == "rx" for a, b in pairwise(log.serial(role)))
            for role in DRIVE_ROLES
        ),
        default=0,
    )
    return busiest / cycles if cycles else 0.0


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
    realtime: bool = False,
    warn: list[str] | None = None,
) -> dict[str, Any]:
    proc, ports = emulator(realtime)
    try:
        config = configuration.load(
            None,
            {
                # A shared machine stalls a process for 100 ms now and then: patient limits
                # keep such a stall from ending the measurement (it shows as overruns).
                "loop": {
                    "rate_hz": rate_hz,
                    "duration_s": seconds,
                    "realtime": realtime,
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
        log = workdir / f"loop-{rate_hz:g}-{pipeline}-{seconds:g}-{realtime}.mcap"
        with logging_cost() as logging_s, loop_phase_cpu() as loop_s:
            result = execute(
                config,
                RealClock(),
                ports,
                log,
                run_metadata(config),
                warn=None if warn is None else warn.append,
            )
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(10)
    recorded = read_log(result.log_path)
    summary = summary_of(recorded)
    loop = [m for _, m in recorded.messages("/loop")]
    cycles = summary["cycles"] or 1
    per_cycle = drive_line_bytes_per_cycle(recorded, cycles)
    return {
        "log": result.log_path,
        "summary": summary,
        "achieved_hz": summary["rate_hz"] or 0.0,
        "overrun_fraction": summary["overruns"] / cycles,
        "period_p99_us": summary["period_us"]["p99"],
        "bytes_per_cycle": per_cycle,
        "device_turns": device_turns_per_cycle(recorded, cycles),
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


def sweep(rates: list[float], seconds: float, workdir: Path, pipeline: bool) -> float | None:
    """Each rate for ``seconds``; the highest sustained. The handoff floor is measured again
    first: a machine's wake-ups change over minutes, and the ceiling is set by this one."""
    handshake = "pipelined requests" if pipeline else "the documented handshake"
    trips_us = handoff.round_trips_us()
    handoff_us = trips_us[len(trips_us) // 2]
    print(f"-- EPOS transactions with {handshake}; {handoff.describe(trips_us)}")
    print(
        f"{'rate Hz':>8} {'achieved':>9} {'overruns':>9} {'p99 us':>8} {'B/cycle':>8} "
        f"{'drive wire Hz':>14} {'+ handoffs Hz':>14} {'CPU us/cycle':>13} "
        f"{'I/O p50 us':>11} {'of it wire':>11}"
    )
    sustained = None
    for rate in rates:
        r = trial(rate, seconds, workdir, pipeline)
        if (
            r["achieved_hz"] >= SUSTAINED[0] * rate
            and r["overrun_fraction"] < SUSTAINED[1]
            and not r["fault"]
        ):
            sustained = rate
        turns = r["device_turns"]
        handed_hz = 1e6 / (r["wire_us"] + turns * handoff_us)
        print(
            f"{rate:8.0f} {r['achieved_hz']:9.1f} {100 * r['overrun_fraction']:8.1f}% "
            f"{r['period_p99_us']:8.0f} {r['bytes_per_cycle']:8.1f} "
            f"{r['drive_wire_limit_hz']:14.1f} {handed_hz:14.1f} {r['process_cpu_us']:13.0f} "
            f"{r['io_p50_us']:11.0f} {r['wire_us']:11.0f}"
            + (f"  fault: {r['fault']}" if r["fault"] else "")
        )
        wire = r["drive_wire_limit_hz"]
    # Three bounds, all printed: the drive line's bytes per cycle at its baud (what the issue
    # calls wire-limited); those bytes with a handoff floor's p50 for each device turn (the
    # least a cycle against an emulator in another process costs on this machine, no Python
    # run on either side); and the IMU's own sample rate, above which a cycle reuses a sample.
    handed = f"{handed_hz:.0f} Hz: {turns:.1f} device turns a cycle, {handoff_us:.0f} us each"
    print(
        "highest rate sustained (>= 99 % achieved, < 1 % overruns): "
        + (f"{sustained:g} Hz" if sustained else "none of those tried")
        + f", {(sustained or 0) / wire:.2f} x the drive line's wire-limited rate ({wire:.0f} Hz)"
        + f", {(sustained or 0) / handed_hz:.2f} x that with the handoffs ({handed})"
        + f", {(sustained or 0) / IMU_FRAME_RATE_HZ:.2f} x the IMU's sample rate"
    )
    return sustained


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="each rate of the sweep")
    parser.add_argument("--rates", default="100,125,150,160,175,185,200")
    parser.add_argument(
        "--main-seconds", type=float, default=60.0, help="the 100 Hz run the host figures use"
    )
    args = parser.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",")]
    print("control loop vs the emulated robot (emulate in its own process), real time")
    cut_timer_slack()  # as the loop's thread runs, for a comparable noise floor
    floor = noise_floor(100.0, min(args.seconds * 3, 10.0))
    print(
        f"noise floor, a bare 100 Hz sleep loop without I/O: {floor['hz']:.1f} Hz achieved, "
        f"{100 * floor['overruns']:.1f}% overruns, wakes late p50 {floor['late_p50_us']:.0f} us "
        f"p99 {floor['late_p99_us']:.0f} us"
    )
    print(handoff.describe(handoff.round_trips_us()))
    floor_turn_us = turn_floor_us()
    print(
        f"system-call floor of a handshake turn (pty write, select, read; no Python): "
        f"{floor_turn_us:.1f} us host CPU, x 16 turns a cycle = {16 * floor_turn_us:.0f} us"
    )
    with tempfile.TemporaryDirectory() as tmp:
        r = trial(100.0, args.main_seconds, Path(tmp), pipeline=False)
        s = r["summary"]
        turn = s["host_turn_latency_us"]
        print(f"-- {args.main_seconds:g} s at 100 Hz, the documented handshake")
        print(
            f"achieved {r['achieved_hz']:.2f} Hz, {100 * r['overrun_fraction']:.2f}% overruns, "
            f"{s['cycles']} cycles" + (f", fault: {r['fault']}" if r["fault"] else "")
        )
        print(
            f"host CPU per cycle in the loop phase: {r['process_cpu_us']:.0f} us (the process: "
            f"{r['user_cpu_us']:.0f} us user, {r['system_cpu_us']:.0f} us system), "
            f"{r['loop_cpu_us']:.0f} us (the loop's thread, median of /loop cpu_us)"
        )
        print(
            f"host turn latency (last byte read to next byte written): p50 {turn['p50']:.1f} "
            f"us, p99 {turn['p99']:.1f} us, max {turn['max']:.1f} us"
        )
        print(
            f"logging: {r['messages']:.1f} messages per cycle, {r['logging_us']:.0f} us per "
            f"cycle; garbage collections inside a cycle: {r['gc_in_cycles']}"
        )
        speed, span_s = verify_speed(r["log"])
        serial_speed, _ = verify_speed(r["log"], one_core=True)
        print(
            f"replay --verify of the {span_s:.0f} s log: {speed:.1f} x real time on "
            f"{forked.usable_cores()} cores ({serial_speed:.1f} x with its checks on one)"
        )
        rt_seconds = min(args.main_seconds, 10.0)
        warned: list[str] = []
        rt = trial(100.0, rt_seconds, Path(tmp), pipeline=False, realtime=True, warn=warned)
        loop_rt = rt["summary"]
        print(
            f"-- {rt_seconds:g} s at 100 Hz with [loop] realtime = true: "
            f"{'; '.join(warned) or 'SCHED_FIFO, mlockall and CPU affinity granted'}"
        )
        print(
            f"achieved {rt['achieved_hz']:.2f} Hz, {100 * rt['overrun_fraction']:.2f}% overruns, "
            f"wakes late p99 {rt['wake_late_p99_us']:.0f} us (without: "
            f"{r['wake_late_p99_us']:.0f} us), host CPU {rt['loop_cpu_us']:.0f} us a cycle, "
            f"turn p99 {loop_rt['host_turn_latency_us']['p99']:.1f} us"
        )
        for pipeline in (False, True):
            sweep(rates, args.seconds, Path(tmp), pipeline)
    print(f"IMU 0x31 stream at the default calculation cycle: {IMU_FRAME_RATE_HZ:.1f} frames/s")


if __name__ == "__main__":
    main()
