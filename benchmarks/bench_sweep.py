"""The sweep engine's throughput: simulated robot-seconds per wall second, per core, both ways.

The same kind of samples (the H-infinity law, 10 s from rest at theta0 in 0-70 degrees, the
pendulum's mass off by up to 20 %) run through the scalar ``simulate`` one at a time and
through the batch simulator a batch at a time, in this one process; then a whole campaign on
every core through the process pool. Medians of repeats, with their range as the noise floor.
Run: ``python -m benchmarks sweep``.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from twip_hil.campaign import inputs
from twip_hil.campaign.engine import robot_s, run_batch
from twip_hil.campaign.execute import cpu_count
from twip_hil.campaign.spec import SweepSpec, parse_axis
from twip_hil.campaign.sweep import MAX_BATCH, run_sweep
from twip_hil.control.controller import HInfController
from twip_hil.control.model import TwipParams
from twip_hil.sim import SimConfig, simulate

REPEATS = 5
SCALAR_SAMPLES = 8
DURATION_S = 10.0


def samples(n: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    base = SweepSpec(duration_s=DURATION_S).base()
    return [
        {**base, "theta0_deg": float(theta0), "err_m": float(err)}
        for theta0, err in zip(rng.uniform(0, 70, n), rng.uniform(-0.2, 0.2, n), strict=True)
    ]


class Rates:
    """Robot-seconds per wall second and per CPU second of this process (the CPU figure is
    what the core gives when other work on a shared machine takes turns on it)."""

    def __init__(self) -> None:
        self.wall: list[float] = []
        self.cpu: list[float] = []

    def measure(self, run: Callable[[], float]) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        robot_s = run()
        self.wall.append(robot_s / (time.perf_counter() - wall))
        self.cpu.append(robot_s / (time.process_time() - cpu))


def scalar_runs(batch: list[dict]) -> float:
    nominal = TwipParams()
    simulated = 0.0
    for s in batch:
        config = SimConfig(theta0_deg=s["theta0_deg"], duration_s=s["duration_s"])
        trace = simulate(inputs.plant_params(s), HInfController(nominal), config)
        simulated += trace.fault_t_s if trace.fault_t_s is not None else s["duration_s"]
    return simulated


def batch_runs(batch: list[dict]) -> float:
    outcomes = run_batch(batch)
    rows = [{k: v[i] for k, v in outcomes.items()} for i in range(len(batch))]
    return sum(robot_s(s, row) for s, row in zip(batch, rows, strict=True))


def median_and_range(rates: list[float]) -> str:
    return f"{statistics.median(rates):7.0f} (range {min(rates):.0f}-{max(rates):.0f})"


def main() -> None:
    scalar, batched = Rates(), Rates()
    for seed in range(REPEATS):  # interleaved, so that both see the same load
        scalar.measure(lambda seed=seed: scalar_runs(samples(SCALAR_SAMPLES, seed)))
        batched.measure(lambda seed=seed: batch_runs(samples(MAX_BATCH, seed)))
    print(
        f"one core, hinf, {DURATION_S:g} s runs from theta0 in 0-70 deg, err_m within 20 %, "
        f"median of {REPEATS}; robot-s per wall s | per CPU s:"
    )
    for name, rates in ((f"scalar simulate(), {SCALAR_SAMPLES} runs", scalar),
                        (f"batch of {MAX_BATCH} (numpy)", batched)):  # fmt: skip
        print(f"  {name:26s} {median_and_range(rates.wall)} | {median_and_range(rates.cpu)}")
    for clock in ("wall", "cpu"):
        ratios = [
            b / s for b, s in zip(getattr(batched, clock), getattr(scalar, clock), strict=True)
        ]
        print(
            f"  batch / scalar, {clock:4s} {statistics.median(ratios):6.1f}x "
            f"(range {min(ratios):.1f}-{max(ratios):.1f}x)"
        )

    workers = cpu_count()
    spec = SweepSpec(
        axes=[parse_axis("theta0_deg=0:70:0.02"), parse_axis("err_m=-0.2,0.2")],
        duration_s=DURATION_S,
    )
    result = run_sweep(spec, workers=workers)
    rate = result.robot_s / result.wall_s
    print(
        f"campaign on every core (process pool, {workers} workers, {len(result.rows)} samples, "
        f"{result.wall_s:.1f} s incl. start-up):"
    )
    print(f"  {rate:8.0f} robot-s/s, {rate / workers:.0f} per core")


if __name__ == "__main__":
    main()
