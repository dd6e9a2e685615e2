"""Many simulated runs stepped together as numpy arrays: the campaigns' engine.

Each sample is what :func:`twip_hil.sim.simulate` runs: the controller every 1 / rate_hz s, its
torque saturated at the motor pair's limit and held while the plant (eqs. 1-2) is integrated in
RK4 steps of at most 1 ms, a push entering as tau_p, the run ending once |theta| passes the tilt
limit. The plant's parameters may differ per sample (the plant errors) while the controller
keeps its own model; a sample may also see its measurements late, noisy or quantized.

The arithmetic is the scalar path's, operation for operation, on arrays instead of floats, so a
sample agrees with the scalar run to rounding. The cost of a step is a fixed numpy overhead per
operation plus a few ns per sample: batches of hundreds to thousands of samples make it cheap.
Samples that fall are dropped from the arrays, so they cost nothing afterwards.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocols.gx1 import ANGLE_RAD_PER_COUNT
from twip_hil.control.controller import HInfWeights, LqrController
from twip_hil.control.model import FC, TwipParams, control_steps

SETTLED_RAD = math.radians(2.0)
"""Settled: |theta| below 2 degrees, as in the run summary."""

TAIL_FRACTION = 0.2
"""The tail over which the RMS of theta and tau are taken: the last 20 % of the control cycles."""


class BatchPlant:
    """The plant's constants per sample, as the scalar model derives them from TwipParams."""

    def __init__(self, plants: Sequence[TwipParams]) -> None:
        def column(values: object) -> np.ndarray:
            return np.array(values, dtype=float)

        self.Muu = column([p.Muu for p in plants])
        self.Mcc = column([p.Mcc for p in plants])
        self.mlr = column([p.mlr for p in plants])
        self.mgl = column([p.m * p.g * p.l for p in plants])
        self.k = column([p.k for p in plants])
        self.MuuMcc = self.Muu * self.Mcc
        self.limit_Nm = column([p.pair_torque_limit_Nm for p in plants])

    def take(self, keep: np.ndarray) -> None:
        for name in ("Muu", "Mcc", "mlr", "mgl", "k", "MuuMcc", "limit_Nm"):
            setattr(self, name, getattr(self, name)[keep])

    def rk4_step(self, x: np.ndarray, tau: np.ndarray, dt_s: float) -> None:
        """``model.rk4_step`` for every sample, in place; tau (motor plus push) held over it.

        ``x`` is (6, n): rows 0-3 the state (phi, theta, phi_dot, theta_dot), rows 4-5 room
        for the accelerations. Each stage is laid out the same way, so rows 2-5 of a stage
        are its derivative and a stage's state is one call away from the previous one's.
        The arithmetic is the scalar step's in the same order, on preallocated arrays: at a
        thousand samples numpy's cost is in the calls and temporaries, not in the flops.
        """
        h = 0.5 * dt_s
        stages = np.empty((3, *x.shape))
        work = np.empty((8, x.shape[1]))
        self._accelerations(x, tau, work[:6])
        previous = x
        for stage, step in zip(stages, (h, h, dt_s), strict=True):
            np.multiply(step, previous[2:6], out=stage[0:4])
            stage[0:4] += x[0:4]
            self._accelerations(stage, tau, work[:6])
            previous = stage
        k2, k3, k4 = stages[0][2:6], stages[1][2:6], stages[2][2:6]
        total, twice_k3 = work[0:4], work[4:8]
        np.multiply(2.0, k2, out=total)
        total += x[2:6]
        total += np.multiply(2.0, k3, out=twice_k3)
        total += k4
        total *= dt_s / 6.0
        x[0:4] += total

    def _accelerations(self, x: np.ndarray, tau: np.ndarray, work: np.ndarray) -> None:
        """``model.accelerations`` at the state in rows 0-3 of ``x``, into rows 4-5 (phi_dd,
        theta_dd); work: 6 scratch arrays."""
        theta, phi_dot, theta_dot, phi_dd, theta_dd = x[1], x[2], x[3], x[4], x[5]
        s, Muc, drive, rhs_u, rhs_c, det = work
        np.sin(theta, out=s)
        np.cos(theta, out=Muc)
        Muc *= self.mlr
        np.multiply(self.k, phi_dot, out=drive)
        np.subtract(tau, drive, out=drive)
        np.multiply(self.mlr, s, out=rhs_u)
        rhs_u *= theta_dot
        rhs_u *= theta_dot
        rhs_u += drive
        np.multiply(self.mgl, s, out=rhs_c)
        rhs_c -= drive
        np.multiply(Muc, Muc, out=det)
        np.subtract(self.MuuMcc, det, out=det)
        np.multiply(self.Mcc, rhs_u, out=phi_dd)
        np.multiply(Muc, rhs_c, out=s)
        phi_dd -= s
        phi_dd /= det
        np.multiply(self.Muu, rhs_c, out=theta_dd)
        np.multiply(Muc, rhs_u, out=s)
        theta_dd -= s
        theta_dd /= det


class BatchHInf:
    """``HInfController.torque`` on arrays: one nominal model, weights per sample."""

    name = "hinf"

    def __init__(self, params: TwipParams, weights: Sequence[HInfWeights]) -> None:
        self.p = params
        p = params
        self._Gsu = (p.m * p.l) ** 2 * p.g * p.r
        self._Grc = -p.m * p.g * p.l
        self._mlr2 = p.mlr * p.mlr
        rho = np.array([w.rho for w in weights])
        nu = np.array([w.nu for w in weights])
        mu = np.array([w.mu for w in weights])
        self.nu_rho = nu / rho
        self.mu_rho = mu / rho
        self.rho_nu = rho / nu
        self.mu_nu = mu / nu
        self.inv_wus2 = 1.0 / np.array([w.wus for w in weights]) ** 2
        self.inv_wur2 = 1.0 / np.array([w.wur for w in weights]) ** 2

    def take(self, keep: np.ndarray) -> None:
        for name in ("nu_rho", "mu_rho", "rho_nu", "mu_nu", "inv_wus2", "inv_wur2"):
            setattr(self, name, getattr(self, name)[keep])

    def torque(
        self, theta: np.ndarray, theta_dot: np.ndarray, phi_dot: np.ndarray, ref: np.ndarray
    ) -> np.ndarray:
        p = self.p
        s = np.sin(theta)
        c = np.cos(theta)
        Muc = p.mlr * c
        uc = Muc / p.Mcc
        cu = Muc / p.Muu
        k_phi_dot = p.k * phi_dot
        Msu = p.Muu - Muc * uc
        Mrc = p.Mcc - Muc * cu
        Csc = -p.mlr * s * theta_dot
        Crc = self._mlr2 * s * c * theta_dot / p.Muu
        Ksu = k_phi_dot * (1.0 + uc)
        Krc = -k_phi_dot * (1.0 + cu)
        Gsu = self._Gsu * s * c / p.Mcc
        Grc = self._Grc * s
        x1 = phi_dot - ref

        stab = (Csc - uc * self.inv_wur2) / Msu
        KDsu = self.inv_wus2 / Msu
        KDsc = stab * self.nu_rho
        KPsc = stab * self.mu_rho
        KDru = -cu * self.inv_wus2 / Mrc * self.rho_nu
        reg = (Crc + self.inv_wur2) / Mrc
        KDrc = self.mu_nu + reg
        KPrc = self.mu_nu * reg

        phi_dd = -KDsu * x1 - KDsc * theta_dot - KPsc * theta
        theta_dd = -KDru * x1 - KDrc * theta_dot - KPrc * theta
        Gamma_su = Msu * phi_dd + Csc * theta_dot + Ksu + Gsu
        Gamma_rc = Mrc * theta_dd + Crc * theta_dot + Krc + Grc
        return (Gamma_rc + cu * Gamma_su) / (FC * (1.0 - cu * uc))


class BatchLqr:
    """``LqrController.torque`` on arrays (the gains of the nominal model)."""

    name = "lqr"

    def __init__(self, params: TwipParams) -> None:
        self.k = params.k
        self.gains = LqrController(params).gains

    def take(self, keep: np.ndarray) -> None:
        """Nothing per sample."""

    def torque(
        self, theta: np.ndarray, theta_dot: np.ndarray, phi_dot: np.ndarray, ref: np.ndarray
    ) -> np.ndarray:
        k1, k2, k3 = self.gains
        return self.k * ref - (k1 * (phi_dot - ref) + k2 * theta_dot + k3 * theta)


class BatchScalar:
    """A scalar controller per sample (a user's, with no vectorized form), stepped in turn.

    A sample whose controller raises or returns no finite torque is given NaN, which makes it
    fall at once: the campaign records it as not recovered, and the other samples go on.
    """

    def __init__(self, controllers: Sequence[Any]) -> None:
        self.controllers = list(controllers)
        self.name = self.controllers[0].name if self.controllers else ""

    def take(self, keep: np.ndarray) -> None:
        self.controllers = [c for c, kept in zip(self.controllers, keep, strict=True) if kept]

    def torque(
        self, theta: np.ndarray, theta_dot: np.ndarray, phi_dot: np.ndarray, ref: np.ndarray
    ) -> np.ndarray:
        out = np.empty(len(self.controllers))
        rows = zip(self.controllers, theta.tolist(), theta_dot.tolist(), phi_dot.tolist(),
                   ref.tolist(), strict=True)  # fmt: skip
        for i, (controller, *inputs) in enumerate(rows):
            try:
                out[i] = controller.torque(*inputs)
            except Exception:  # the user's code: this sample faults, the batch goes on
                out[i] = math.nan
        out[~np.isfinite(out)] = math.nan  # an infinite torque must not pass as saturated
        return out


class BatchVectorized:
    """A user's controller with a vectorized form: one instance for the batch, whose
    ``torque_batch(theta, theta_dot, phi_dot, phi_dot_ref)`` takes the samples' arrays and
    returns their torques; ``take(keep)``, if it has one, is told which samples remain after
    some fell (a controller with state per sample drops theirs). A call that raises, or a
    result of the wrong shape, faults the whole batch's samples; a torque that is not finite,
    its sample's."""

    def __init__(self, controller: Any) -> None:
        self.controller = controller
        self.name = controller.name

    def take(self, keep: np.ndarray) -> None:
        take = getattr(self.controller, "take", None)
        if callable(take):
            take(keep)

    def torque(
        self, theta: np.ndarray, theta_dot: np.ndarray, phi_dot: np.ndarray, ref: np.ndarray
    ) -> np.ndarray:
        try:
            out = np.asarray(
                self.controller.torque_batch(theta, theta_dot, phi_dot, ref), dtype=float
            )
        except Exception:  # the user's code: these samples fault
            return np.full(theta.shape, math.nan)
        if out.shape != theta.shape:
            return np.full(theta.shape, math.nan)
        return np.where(np.isfinite(out), out, math.nan)


@dataclass
class BatchRuns:
    """What differs per sample besides the plant and the weights (arrays of length n)."""

    theta0_rad: np.ndarray
    theta_dot0_rad_s: np.ndarray
    phi_dot0_rad_s: np.ndarray
    phi_dot_ref_rad_s: np.ndarray
    push_Nm: np.ndarray
    push_start_s: np.ndarray
    push_duration_s: np.ndarray
    delay_s: np.ndarray
    gyro_noise_rad_s: np.ndarray
    noise_seed: np.ndarray
    quantize: np.ndarray


@dataclass
class BatchResult:
    """Per-sample outcomes; ``trajectory`` (cycles, n, 4: phi, theta, phi_dot, theta_dot at
    each control instant, NaN after a fall) only when asked for."""

    cycles_run: np.ndarray
    fell: np.ndarray
    settling_time_s: np.ndarray  # NaN: never settled, or fell
    max_abs_theta_rad: np.ndarray
    peak_abs_tau_Nm: np.ndarray
    saturated_fraction: np.ndarray
    phi_dot_final_rad_s: np.ndarray
    tail_rms_theta_rad: np.ndarray  # NaN: fell before the tail
    tail_rms_tau_Nm: np.ndarray
    period_s: float
    trajectory: np.ndarray | None = field(default=None, repr=False)

    @property
    def recovered(self) -> np.ndarray:
        return ~self.fell & ~np.isnan(self.settling_time_s)

    @property
    def robot_s(self) -> float:
        """Simulated seconds, summed over the samples (each until it ended)."""
        return float(self.cycles_run.sum()) * self.period_s


class _Stats:
    """Running outcome figures of the samples, updated at every control instant."""

    def __init__(self, n: int, cycles: int) -> None:
        self.tail_from = cycles - max(1, round(TAIL_FRACTION * cycles))
        self.last_outside = np.full(n, -1)
        self.cycles_run = np.zeros(n, dtype=int)
        self.max_abs_theta = np.zeros(n)
        self.peak_abs_tau = np.zeros(n)
        self.saturated = np.zeros(n, dtype=int)
        self.phi_dot_final = np.zeros(n)
        self.tail_theta2 = np.zeros(n)
        self.tail_tau2 = np.zeros(n)
        self.fell = np.zeros(n, dtype=bool)

    def cycle(self, idx, cycle, theta, phi_dot, tau_asked, tau) -> None:
        abs_theta = np.abs(theta)
        self.last_outside[idx[abs_theta >= SETTLED_RAD]] = cycle
        self.cycles_run[idx] = cycle + 1
        self.max_abs_theta[idx] = np.maximum(self.max_abs_theta[idx], abs_theta)
        self.peak_abs_tau[idx] = np.maximum(self.peak_abs_tau[idx], np.abs(tau))
        self.saturated[idx] += tau != tau_asked
        self.phi_dot_final[idx] = phi_dot
        if cycle >= self.tail_from:
            self.tail_theta2[idx] += theta * theta
            self.tail_tau2[idx] += tau * tau

    def result(self, period_s: float, trajectory: np.ndarray | None) -> BatchResult:
        run = self.cycles_run
        settled = ~self.fell & (self.last_outside < run - 1)
        settling = np.where(settled, (self.last_outside + 1) * period_s, np.nan)
        tail = run - self.tail_from
        with np.errstate(invalid="ignore", divide="ignore"):
            tail_theta = np.where(tail > 0, np.sqrt(self.tail_theta2 / tail), np.nan)
            tail_tau = np.where(tail > 0, np.sqrt(self.tail_tau2 / tail), np.nan)
        return BatchResult(
            cycles_run=run,
            fell=self.fell,
            settling_time_s=settling,
            max_abs_theta_rad=self.max_abs_theta,
            peak_abs_tau_Nm=self.peak_abs_tau,
            saturated_fraction=self.saturated / np.maximum(run, 1),
            phi_dot_final_rad_s=self.phi_dot_final,
            tail_rms_theta_rad=np.where(self.fell, np.nan, tail_theta),
            tail_rms_tau_Nm=np.where(self.fell, np.nan, tail_tau),
            period_s=period_s,
            trajectory=trajectory,
        )


class _Sensors:
    """What the controller reads: the state ``delay_s`` ago (to the plant step), theta at the
    IMU's angle resolution where ``quantize``, theta_dot with white noise of ``gyro_noise``."""

    def __init__(self, runs: BatchRuns, dt_s: float, cycles: int, initial: np.ndarray) -> None:
        self.delay_steps = np.rint(runs.delay_s / dt_s).astype(int)
        self.slots = int(self.delay_steps.max(initial=0)) + 1
        self.history = np.repeat(initial[None], self.slots, axis=0) if self.slots > 1 else None
        self.quantize = runs.quantize.astype(bool)
        self.noise = None  # per cycle and sample, each sample's own seeded draws
        noisy = np.flatnonzero(runs.gyro_noise_rad_s > 0)
        if len(noisy):
            self.noise = np.zeros((cycles, len(initial[0])))
            for i in noisy:
                draws = np.random.default_rng(int(runs.noise_seed[i])).standard_normal(cycles)
                self.noise[:, i] = runs.gyro_noise_rad_s[i] * draws

    def take(self, keep: np.ndarray) -> None:
        self.delay_steps = self.delay_steps[keep]
        self.quantize = self.quantize[keep]
        if self.history is not None:
            self.history = self.history[:, :, keep]

    def store(self, step: int, x: np.ndarray) -> None:
        """Keep the state after plant step ``step`` (the state at step * dt_s)."""
        if self.history is not None:
            self.history[step % self.slots] = x[1:4]

    def read(self, step: int, cycle: int, idx: np.ndarray, x: np.ndarray):
        """(theta, phi_dot, theta_dot) as measured at plant step ``step``."""
        theta, phi_dot, theta_dot = x[1], x[2], x[3]
        if self.history is not None:
            slots = (step - self.delay_steps) % self.slots
            columns = np.arange(len(slots))
            theta = self.history[slots, 0, columns]
            phi_dot = self.history[slots, 1, columns]
            theta_dot = self.history[slots, 2, columns]
        if self.quantize.any():
            counts = np.rint(theta / ANGLE_RAD_PER_COUNT)
            theta = np.where(self.quantize, counts * ANGLE_RAD_PER_COUNT, theta)
        if self.noise is not None:
            theta_dot = theta_dot + self.noise[cycle, idx]
        return theta, phi_dot, theta_dot


def simulate_batch(
    plant: BatchPlant,
    controller: BatchHInf | BatchLqr | BatchScalar | BatchVectorized,
    runs: BatchRuns,
    *,
    rate_hz: float,
    duration_s: float,
    tilt_limit_rad: float,
    record: bool = False,
) -> BatchResult:
    """Run every sample of the batch for ``duration_s`` (or until it falls); see the module.

    ``plant``, ``controller`` and ``runs`` are consumed: samples that fall are cut out of them.
    """
    period_s, substeps, dt_s = control_steps(rate_hz)
    cycles = round(duration_s * rate_hz)
    n = len(runs.theta0_rad)
    idx = np.arange(n)
    x = np.zeros((6, n))  # the state in rows 0-3, see BatchPlant.rk4_step
    x[1], x[2], x[3] = runs.theta0_rad, runs.phi_dot0_rad_s, runs.theta_dot0_rad_s
    sensors = _Sensors(runs, dt_s, cycles, x[1:4])
    ref = runs.phi_dot_ref_rad_s
    push = (runs.push_Nm, runs.push_start_s, runs.push_start_s + runs.push_duration_s)
    stats = _Stats(n, cycles)
    trajectory = np.full((cycles, n, 4), np.nan) if record else None

    for cycle in range(cycles):
        t_s = cycle * period_s
        if trajectory is not None:
            trajectory[cycle, idx] = x[0:4].T
        theta_m, phi_dot_m, theta_dot_m = sensors.read(cycle * substeps, cycle, idx, x)
        tau_asked = controller.torque(theta_m, theta_dot_m, phi_dot_m, ref)
        tau = np.minimum(np.maximum(tau_asked, -plant.limit_Nm), plant.limit_Nm)
        stats.cycle(idx, cycle, x[1], x[2], tau_asked, tau)
        for step in range(substeps):
            t_mid = t_s + step * dt_s + 0.5 * dt_s
            pushing = (push[1] <= t_mid) & (t_mid < push[2])
            tau_total = tau + np.where(pushing, push[0], 0.0) if pushing.any() else tau
            plant.rk4_step(x, tau_total, dt_s)
            sensors.store(cycle * substeps + step + 1, x)

        down = ~(np.abs(x[1]) < tilt_limit_rad)
        if down.any():
            fallen = idx[down]
            stats.max_abs_theta[fallen] = np.maximum(
                stats.max_abs_theta[fallen], np.abs(x[1][down])
            )
            stats.fell[fallen] = True
            keep = ~down
            idx = idx[keep]
            x = x[:, keep]
            ref = ref[keep]
            push = tuple(values[keep] for values in push)
            for part in (plant, controller, sensors):
                part.take(keep)
            if not len(idx):
                break
    return stats.result(period_s, trajectory)
