"""The control loop against the emulated robot in real time: the highest rate it sustains,
beside the rate the wires allow, and the host's CPU time per cycle.

The emulated robot runs in its own process (``twip-hil emulate``), so ``time.process_time``
here counts the host side alone: drivers, codecs, controller and recorder.

    python benchmarks/bench_loop.py [--seconds S] [--rates 100,150,...]
"""

from __future__ import annotations

import argparse
import base64
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from twip_hil.clock import RealClock
from twip_hil.host import config as configuration
from twip_hil.host.run import execute
from twip_hil.record.logread import read_log
from twip_hil.record.summary import summarize

BITS_PER_BYTE = 10
IMU_FRAME_RATE_HZ = 1 / 0.0065536  # one 0x31 frame per calculation cycle at the defaults


def emulator() -> tuple[subprocess.Popen[str], dict[str, str]]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "twip_hil", "emulate"], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None
    return proc, json.loads(proc.stdout.readline())


def bytes_per_cycle(log: Path, cycles: int) -> dict[str, float]:
    """Bytes both ways on each drive line per control cycle, from the raw serial taps."""
    recorded = read_log(log)
    out = {}
    for role in ("left", "right"):
        total = sum(
            len(base64.b64decode(m["data"]))
            for direction in ("rx", "tx")
            for _, m in recorded.messages(f"/serial/{role}/{direction}")
        )
        out[role] = total / cycles
    return out


def trial(rate_hz: float, seconds: float, workdir: Path, pipeline: bool) -> dict[str, float]:
    proc, ports = emulator()
    try:
        config = configuration.load(
            None,
            {
                "loop": {"rate_hz": rate_hz, "duration_s": seconds},
                "imu": {"port": ports["imu"]},
                "drives": {
                    "left_port": ports["left"],
                    "right_port": ports["right"],
                    "pipeline": pipeline,
                },
            },
        )
        log = workdir / f"loop-{rate_hz:g}-{pipeline}.mcap"
        cpu0 = time.process_time()
        result = execute(config, RealClock(), ports, log, {"rate_hz": rate_hz})
        cpu_s = time.process_time() - cpu0
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(10)
    summary = summarize(result.log_path)
    cycles = summary["cycles"]
    per_cycle = bytes_per_cycle(result.log_path, cycles)
    drive_wire_hz = min(config.drives.baud / BITS_PER_BYTE / b for b in per_cycle.values())
    return {
        "rate_hz": rate_hz,
        "achieved_hz": cycles / summary["duration_s"] if summary["duration_s"] else 0.0,
        "overrun_fraction": summary["overruns"] / cycles if cycles else 1.0,
        "period_p99_us": summary["period_us"]["p99"],
        "bytes_per_cycle": max(per_cycle.values()),
        "wire_limit_hz": min(drive_wire_hz, IMU_FRAME_RATE_HZ),
        "drive_wire_limit_hz": drive_wire_hz,
        "cpu_us_per_cycle": 1e6 * cpu_s / cycles if cycles else float("nan"),
        "fault": result.reason or "",
    }


def noise_floor(rate_hz: float, seconds: float) -> tuple[float, float]:
    """A bare loop on the same absolute deadlines, no I/O: (achieved Hz, overrun fraction).

    What this machine's scheduling alone costs a fixed-rate loop; the runs above cannot do
    better than this.
    """
    clock, period = RealClock(), 1.0 / rate_hz
    t0 = clock.now()
    k = cycles = overruns = 0
    while (now := clock.now()) < t0 + seconds:
        cycles += 1
        k += 1
        if now > t0 + k * period:
            overruns += 1
            k = int((now - t0) / period) + 1
        clock.sleep_until(t0 + k * period)
    return cycles / seconds, overruns / cycles


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--rates", default="100,125,150,175,200")
    args = parser.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",")]
    print("control loop vs the emulated robot (emulate in its own process), real time")
    floor_hz, floor_overruns = noise_floor(rates[0], args.seconds)
    print(
        f"noise floor, a bare {rates[0]:g} Hz sleep loop without I/O: {floor_hz:.1f} Hz "
        f"achieved, {100 * floor_overruns:.1f}% overruns"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for pipeline in (False, True):
            handshake = "pipelined requests" if pipeline else "the documented handshake"
            print(f"-- EPOS transactions with {handshake}")
            print(
                f"{'rate Hz':>8} {'achieved':>9} {'overruns':>9} {'p99 us':>8} {'B/cycle':>8} "
                f"{'drive wire Hz':>14} {'CPU us/cycle':>13}"
            )
            sustained = None
            for rate in rates:
                r = trial(rate, args.seconds, Path(tmp), pipeline)
                ok = (
                    r["achieved_hz"] >= 0.99 * rate
                    and r["overrun_fraction"] < 0.01
                    and not r["fault"]
                )
                if ok:
                    sustained = rate
                print(
                    f"{rate:8.0f} {r['achieved_hz']:9.1f} {100 * r['overrun_fraction']:8.1f}% "
                    f"{r['period_p99_us']:8.0f} {r['bytes_per_cycle']:8.1f} "
                    f"{r['drive_wire_limit_hz']:14.1f} {r['cpu_us_per_cycle']:13.0f}"
                    + (f"  fault: {r['fault']}" if r["fault"] else "")
                )
            print(
                "highest rate sustained (>= 99 % achieved, < 1 % overruns): "
                + (f"{sustained:g} Hz" if sustained else "none of those tried")
            )
    print(f"IMU 0x31 stream at the default calculation cycle: {IMU_FRAME_RATE_HZ:.1f} frames/s")


if __name__ == "__main__":
    main()
