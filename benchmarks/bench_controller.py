"""Controller step time and the speed of ``sim``: medians over repeats, printed.

The H-infinity law runs in scalar Python because a cycle's arithmetic is a few dozen flops on
2x2 matrices: the same evaluation with small numpy arrays (below) is timed beside it to show
what array overhead would cost. Run: ``python -m benchmarks controller``.
"""

from __future__ import annotations

import math
import statistics
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

from twip_hil.control.controller import HInfController, HInfWeights, LqrController
from twip_hil.control.model import FC, TwipParams, normalized, rk4_step
from twip_hil.sim import SCENARIOS, run_sim, simulate

STATE = (0.6, -0.8, 1.5)  # theta_rad, theta_dot_rad_s, phi_dot_rad_s
REPEATS = 7


class NumpyHInf:
    """The same law as HInfController, with the per-cycle matrices as numpy arrays."""

    def __init__(self, params: TwipParams, weights: HInfWeights) -> None:
        self.params = params
        w = weights
        self.t = np.array([[w.rho, 0.0, 0.0], [0.0, w.nu, w.mu]])
        self.t_c_inv = np.diag([1 / w.rho, 1 / w.nu])
        self.r_inv = np.diag([1 / w.wus**2, 1 / w.wur**2])
        self.mu = w.mu

    def torque(self, theta: float, theta_dot: float, phi_dot: float, ref: float = 0.0) -> float:
        n = normalized(self.params, theta, theta_dot, phi_dot)
        m_bar = np.array([[n.Msu, 0.0], [0.0, n.Mrc]])
        c_bar = np.array([[n.Csu, n.Csc], [n.Cru, n.Crc]])
        tm = np.array([[1.0, n.TMsc], [n.TMru, 1.0]])
        x = np.array([phi_dot - ref, theta_dot, theta])
        tx = self.t @ x
        position = np.array([0.0, self.mu * theta_dot])
        qdd = -self.t_c_inv @ (np.linalg.solve(m_bar, c_bar @ tx + tm @ self.r_inv @ tx) + position)
        k_g = np.array([n.Ksu + n.Gsu, n.Krc + n.Grc])
        gamma = m_bar @ qdd + c_bar @ np.array([phi_dot, theta_dot]) + k_g
        return float((gamma[1] - n.TMru * gamma[0]) / (FC * (1.0 - n.TMru * n.TMsc)))


def ns_per_call(fn, number: int) -> float:
    """Median over REPEATS of the mean time per call, in ns."""
    runs = timeit.repeat(fn, number=number, repeat=REPEATS)
    return statistics.median(runs) / number * 1e9


def sim_speed(config, record: bool) -> float:
    """Median simulated seconds per real second for ``config``."""
    params = TwipParams()
    ratios = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(3):
            started = time.perf_counter()
            if record:
                run_sim(config, Path(tmp) / f"run-{i}.mcap", params=params)
            else:
                simulate(params, HInfController(params), config)
            ratios.append(config.duration_s / (time.perf_counter() - started))
    return statistics.median(ratios)


def main() -> None:
    params = TwipParams()
    hinf = HInfController(params)
    numpy_hinf = NumpyHInf(params, hinf.weights)
    lqr = LqrController(params)
    assert math.isclose(numpy_hinf.torque(*STATE), hinf.torque(*STATE), rel_tol=1e-12)

    rows = [
        ("hinf torque (pure Python)", ns_per_call(lambda: hinf.torque(*STATE), 20_000)),
        ("hinf evaluate, with terms", ns_per_call(lambda: hinf.evaluate(*STATE), 20_000)),
        ("hinf torque (numpy arrays)", ns_per_call(lambda: numpy_hinf.torque(*STATE), 2_000)),
        ("lqr torque", ns_per_call(lambda: lqr.torque(*STATE), 50_000)),
        (
            "plant rk4_step (1 ms)",
            ns_per_call(lambda: rk4_step(params, (0.0, 0.6, 1.5, -0.8), 2.0, 0.0, 0.001), 20_000),
        ),
    ]
    print(f"controller step, median of {REPEATS} repeats:")
    for name, ns in rows:
        print(f"  {name:28s} {ns:9.0f} ns/call")
    print(f"  numpy / pure Python: {rows[2][1] / rows[0][1]:.1f}x slower")

    print("sim, simulated/real time ratio (median of 3):")
    for name in ("fig3", "fig4"):
        config = SCENARIOS[name]
        core = sim_speed(config, record=False)
        logged = sim_speed(config, record=True)
        print(
            f"  {name} ({config.duration_s:g} s at {config.rate_hz:g} Hz, plant 1 kHz): "
            f"{core:6.0f}x without the log, {logged:6.0f}x recording MCAP"
        )


if __name__ == "__main__":
    main()
