"""What the MCAP log costs the control loop, and how fast ``replay`` reads it back.

1. Logging cost per control cycle: one cycle's worth of messages (/imu, two drive states,
   two setpoints, /control with the H-infinity terms, /loop, six raw serial chunks through the
   taps) recorded on a simulated clock at 100 Hz, so chunks close and flushes happen at the
   rate a real run sees. p50, p99 and max per cycle, medians over repeats; the max includes
   the cycles that compress and write a chunk. Wall time, and the thread's CPU time, which
   leaves out the time other processes on a shared machine took the core. Beside them, the
   same statistics of a fixed pure-Python workload of about the same p50 without any log:
   the machine's own noise floor (on a virtual machine, stolen time counts as CPU time).
2. Replay speed as a multiple of real time: the summary and ``--verify`` on a 10-minute log
   from ``twip-hil sim --duration 600``, and on an emulated-robot run (``twip-hil run --clock
   sim``), whose verify also re-decodes every serial byte.
Run: ``python -m benchmarks log`` (or ``python -m benchmarks.bench_log``).
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from twip_hil.clock import SimClock
from twip_hil.control.controller import HInfController
from twip_hil.record.logread import read_log
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.recorder import Recorder
from twip_hil.record.summary import SUMMARY_TOPICS, summary_of
from twip_hil.record.verify import verify

CYCLES = 6000  # 60 s of log at 100 Hz per repeat
REPEATS = 5
SIM_S = 600.0
RUN_S = 30.0
CLI = [sys.executable, "-m", "twip_hil"]


class QuietPort:
    """A port that always has a 0x31-sized frame to read and takes any write."""

    def read(self, size: int = 1) -> bytes:
        return bytes(range(23))

    def write(self, data: bytes) -> int:
        return len(data)


def log_cycle_costs_us(directory: Path, repeat: int) -> tuple[list[float], list[float]]:
    """Wall and thread CPU time of recording each of CYCLES cycles, in microseconds."""
    clock = SimClock()
    _, terms = HInfController().evaluate(0.1, -0.2, 1.5)
    rec = Recorder(directory / f"cost-{repeat}.mcap", clock, RunMetadata(rate_hz=100.0))
    ports = {role: rec.tap(QuietPort(), role) for role in ("imu", "left", "right")}
    costs, cpu = [], []
    for k in range(CYCLES):
        t = k * 0.01
        clock.sleep_until(t)
        x = 1e-3 * k
        started, started_cpu = time.perf_counter(), time.thread_time()
        ports["imu"].read(23)
        rec.write(
            "/imu",
            {
                "roll_rad": 0.001 + x,
                "pitch_rad": 0.1 - x,
                "yaw_rad": 1.5 + x,
                "accel_mps2": [0.02 + x, -0.01, -9.79 + x],
                "rate_rad_s": [0.001, -0.2 + x, 0.0003],
                "timer_ticks": k,
            },
            t,
        )
        for side, sign in (("left", 1), ("right", -1)):
            ports[side].write(b"\x11\x03\x30\x20\x00\x00\x52\x03\x00\x00\xb4\x1e")
            ports[side].read(8)
            rec.write(f"/drive/{side}/command", {"current_mA": sign * (812 + k % 50)}, t)
            rec.write(
                f"/drive/{side}/state",
                {"velocity_rpm": sign * (1200 + k % 7), "statusword": 0x0637},
                t,
            )
        ports["imu"].write(b"\x31")
        rec.write(
            "/control",
            {
                "theta_rad": 0.1 - x,
                "theta_dot_rad_s": -0.2 + x,
                "phi_dot_rad_s": 1.5 + x,
                "phi_dot_ref_rad_s": 0.0,
                "tau_asked_Nm": 2.345678 + x,
                "tau_sent_Nm": 2.345678 + x,
                "controller": "hinf",
                "terms": terms,
            },
            t,
        )
        rec.write(
            "/loop",
            {
                "cycle": k,
                "period_us": 10000.0 + x,
                "compute_us": 35.2,
                "io_us": 4210.7,
                "overrun": False,
                "missed": 0,
            },
            t,
        )
        costs.append((time.perf_counter() - started) * 1e6)
        cpu.append((time.thread_time() - started_cpu) * 1e6)
    rec.close()
    return costs, cpu


def noise_floor_us(repeat: int) -> tuple[list[float], list[float]]:
    """Wall and thread CPU time of CYCLES runs of a fixed loop as long as a logged cycle."""
    wall, cpu = [], []
    for _ in range(CYCLES):
        started, started_cpu = time.perf_counter(), time.thread_time()
        total = 0
        for i in range(3000):
            total += i
        wall.append((time.perf_counter() - started) * 1e6)
        cpu.append((time.thread_time() - started_cpu) * 1e6)
    return wall, cpu


def print_costs(title: str, runs: list[tuple[list[float], list[float]]]) -> None:
    print(title)
    print(f"  {'':5}{'wall':>10} {'(repeats)':>22} {'thread CPU':>12} {'(repeats)':>20}")
    for name, pick in (
        ("p50", lambda c: statistics.median(c)),
        ("p99", lambda c: sorted(c)[int(0.99 * len(c))]),
        ("max", max),
    ):
        row = f"  {name:5}"
        for column in (0, 1):
            values = [pick(r[column]) for r in runs]
            spread = f"({min(values):.0f} .. {max(values):.0f})"
            row += f"{statistics.median(values):8.1f} us {spread:>20}"
        print(row)


def replay_speed(path: Path, duration_s: float) -> tuple[float, float, list[str]]:
    """Median multiples of real time for the summary and for --verify, and verify's checks."""
    summary_runs, verify_runs = [], []
    checks: list[str] = []
    for _ in range(3):
        started = time.perf_counter()
        summary_of(read_log(path, topics=SUMMARY_TOPICS))
        summary_runs.append(time.perf_counter() - started)
        started = time.perf_counter()
        result = verify(read_log(path))
        verify_runs.append(time.perf_counter() - started)
        if result.mismatch is not None:
            raise SystemExit(f"verify failed on {path}: {result.mismatch.line()}")
        checks = result.checks
    return (
        duration_s / statistics.median(summary_runs),
        duration_s / statistics.median(verify_runs),
        checks,
    )


def record(args: list[str], path: Path) -> float:
    """Run a recording command; returns its wall time."""
    started = time.perf_counter()
    done = subprocess.run([*CLI, *args, "--log", str(path), "--json"], capture_output=True)
    if not path.exists():
        raise SystemExit(f"{' '.join(args)} wrote no log: {done.stderr.decode().strip()}")
    return time.perf_counter() - started


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        runs = [log_cycle_costs_us(directory, r) for r in range(REPEATS)]
        size_kib = (directory / "cost-0.mcap").stat().st_size / 1024
        print_costs(
            f"logging cost per 100 Hz cycle, {CYCLES} cycles x {REPEATS} repeats "
            "(/imu, 2 states, 2 setpoints, /control, /loop, 6 serial chunks: 13 messages):",
            runs,
        )
        print(f"  log size {size_kib / (CYCLES / 100):.1f} KiB per second of run")
        print_costs(
            "noise floor: a fixed pure-Python loop, no log, same count:",
            [noise_floor_us(r) for r in range(REPEATS)],
        )

        sim_log = directory / "sim600.mcap"
        wall = record(["sim", "--duration", f"{SIM_S:g}"], sim_log)
        summary_x, verify_x, checks = replay_speed(sim_log, SIM_S)
        size_mib = sim_log.stat().st_size / 2**20
        print(f"replay of `twip-hil sim --duration {SIM_S:g}` ({size_mib:.1f} MiB, {wall:.1f} s):")
        print(f"  summary {summary_x:7.0f}x real time, verify {verify_x:7.0f}x real time")
        for line in checks:
            print(f"    {line}")

        run_log = directory / "run.mcap"
        wall = record(["run", "--clock", "sim", "--duration", f"{RUN_S:g}"], run_log)
        duration_s = summary_of(read_log(run_log, topics=SUMMARY_TOPICS))["duration_s"]
        summary_x, verify_x, checks = replay_speed(run_log, duration_s)
        size_mib = run_log.stat().st_size / 2**20
        print(
            f"replay of `twip-hil run --clock sim --duration {RUN_S:g}` "
            f"({duration_s:g} s logged, {size_mib:.1f} MiB, recorded in {wall:.1f} s):"
        )
        print(f"  summary {summary_x:7.0f}x real time, verify {verify_x:7.0f}x real time")
        for line in checks:
            print(f"    {line}")


if __name__ == "__main__":
    main()
