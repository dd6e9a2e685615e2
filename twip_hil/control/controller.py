"""The paper's nonlinear H-infinity controller (section 4) and an LQR baseline.

Both take (theta, theta_dot, phi_dot, phi_dot_ref) and return the torque of the two motors
together, unsaturated: the limit belongs to the actuator (``model.saturate``). The H-infinity
law is evaluated every cycle, so it is scalar Python on floats; numpy appears only when the
LQR gains are computed, once, at construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from twip_hil.control.model import FC, TwipParams, linearized, normalized
from twip_hil.errors import UsageError


@dataclass(frozen=True)
class HInfWeights:
    """The tuning of section 4: Q = blkdiag(w1s^2, w1r^2, w2r^2), R = blkdiag(wus^2, wur^2), S = 0.

    w1s, w1r weigh the velocity errors of the stabilized (wheel) and regulated (pendulum)
    dynamics, w2r the pendulum's position error, wus and wur the additional control effort;
    gamma is the attenuation level. Defaults: the values used in the paper's experiments.
    """

    w1s: float = 0.4
    w1r: float = 2.0
    w2r: float = 15.0
    wus: float = 0.4
    wur: float = 0.35
    gamma: float = 5.0

    def __post_init__(self) -> None:
        for name in ("w1s", "w1r", "w2r", "wus", "wur", "gamma"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise UsageError(
                    f"H-infinity weight {name} must be a positive number, got {value!r}"
                )
        if not (self.gamma > self.wus and self.gamma > self.wur):
            raise UsageError(
                f"gamma must exceed wus and wur (eqs. 36-39 have no positive solution otherwise): "
                f"gamma={self.gamma}, wus={self.wus}, wur={self.wur}"
            )

    @property
    def rho(self) -> float:
        """T11, the solution of Riccati eq. (36)."""
        return self.gamma * self.wus * self.w1s / math.sqrt(self.gamma**2 - self.wus**2)

    @property
    def nu(self) -> float:
        """T22, the solution of Riccati eq. (37)."""
        return self.gamma * self.wur * self.w1r / math.sqrt(self.gamma**2 - self.wur**2)

    @property
    def mu(self) -> float:
        """T23, the solution of Riccati eq. (38)."""
        return self.gamma * self.wur * self.w2r / math.sqrt(self.gamma**2 - self.wur**2)

    @property
    def K(self) -> float:
        """The value function's position weight, eq. (39): nu mu (1/wur^2 - 1/gamma^2) > 0."""
        return self.nu * self.mu * (1.0 / self.wur**2 - 1.0 / self.gamma**2)


@runtime_checkable
class Controller(Protocol):
    """What twip-hil runs: a name (logged) and the torque law.

    ``torque`` gets the inclination theta [rad], its rate theta_dot [rad/s], the wheels' mean
    velocity phi_dot [rad/s] and its reference [rad/s], and returns the torque of both motors
    together [N m], unsaturated: the actuator limit stays the host's. Optional, looked up by
    name: ``reset()``, called once before the first cycle, and ``evaluate(...)``, which
    returns ``(torque, terms)`` with named intermediate terms (floats) for ``/control``.
    """

    name: str

    def torque(
        self, theta: float, theta_dot: float, phi_dot: float, phi_dot_ref: float = 0.0
    ) -> float: ...


class Evaluating(Controller, Protocol):
    """A controller that reports its intermediate terms: what the loop and sim call."""

    def evaluate(
        self, theta: float, theta_dot: float, phi_dot: float, phi_dot_ref: float = 0.0
    ) -> tuple[float, dict[str, float]]: ...


HINF_TERMS = (
    "KDsu",
    "KDsc",
    "KPsc",
    "KDru",
    "KDrc",
    "KPrc",
    "phi_dd_rad_s2",
    "theta_dd_rad_s2",
    "Gamma_su_Nm",
    "Gamma_rc_Nm",
)
"""Names of the intermediate terms ``HInfController.evaluate`` reports, in its order."""

LQR_TERMS = ("k_phi_dot", "k_theta_dot", "k_theta")
"""Names of the gains ``LqrController.evaluate`` reports."""


class HInfController:
    """The nonlinear H-infinity law for the entire underactuated system.

    Error x = (phi_dot - phi_dot_ref, theta_dot, theta). The gains at the end of section 4
    give the control acceleration (41) (reference accelerations zero); the normalized model (4)
    turns it into Gamma_su, Gamma_rc, and eq. (42) projects those onto the one torque tau.
    """

    name = "hinf"

    def __init__(self, params: TwipParams | None = None, weights: HInfWeights | None = None):
        self.params = params if params is not None else TwipParams()
        self.weights = weights if weights is not None else HInfWeights()
        w = self.weights
        rho, nu, mu = w.rho, w.nu, w.mu
        self._nu_rho = nu / rho
        self._mu_rho = mu / rho
        self._rho_nu = rho / nu
        self._mu_nu = mu / nu  # = w2r / w1r
        self._inv_wus2 = 1.0 / w.wus**2
        self._inv_wur2 = 1.0 / w.wur**2

    def _compute(
        self, theta: float, theta_dot: float, phi_dot: float, phi_dot_ref: float
    ) -> tuple[float, ...]:
        n = normalized(self.params, theta, theta_dot, phi_dot)
        x1 = phi_dot - phi_dot_ref

        stab = (n.Csc + n.TMsc * self._inv_wur2) / n.Msu  # Msu^-1 (Csc - Muc Mcc^-1 / wur^2)
        KDsu = (n.Csu + self._inv_wus2) / n.Msu
        KDsc = stab * self._nu_rho
        KPsc = stab * self._mu_rho
        KDru = (n.Cru + n.TMru * self._inv_wus2) / n.Mrc * self._rho_nu
        reg = (n.Crc + self._inv_wur2) / n.Mrc  # Mrc^-1 (Crc + 1/wur^2)
        KDrc = self._mu_nu + reg
        KPrc = self._mu_nu * reg

        phi_dd = -KDsu * x1 - KDsc * theta_dot - KPsc * theta
        theta_dd = -KDru * x1 - KDrc * theta_dot - KPrc * theta
        Gamma_su = n.Msu * phi_dd + n.Csu * phi_dot + n.Csc * theta_dot + n.Ksu + n.Gsu
        Gamma_rc = n.Mrc * theta_dd + n.Cru * phi_dot + n.Crc * theta_dot + n.Krc + n.Grc
        # (42): tau = Fc^-1 (1 - Mcu Muu^-1 Muc Mcc^-1)^-1 (Gamma_rc + Mcu Muu^-1 Gamma_su)
        tau = (Gamma_rc - n.TMru * Gamma_su) / (FC * (1.0 - n.TMru * n.TMsc))
        return tau, KDsu, KDsc, KPsc, KDru, KDrc, KPrc, phi_dd, theta_dd, Gamma_su, Gamma_rc

    def torque(
        self, theta: float, theta_dot: float, phi_dot: float, phi_dot_ref: float = 0.0
    ) -> float:
        """tau [N m] for both motors together, unsaturated."""
        return self._compute(theta, theta_dot, phi_dot, phi_dot_ref)[0]

    def evaluate(
        self, theta: float, theta_dot: float, phi_dot: float, phi_dot_ref: float = 0.0
    ) -> tuple[float, dict[str, float]]:
        """tau and the intermediate terms (gains, control accelerations, Gamma), for logging."""
        tau, *terms = self._compute(theta, theta_dot, phi_dot, phi_dot_ref)
        return tau, dict(zip(HINF_TERMS, terms, strict=True))


def solve_care(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The stabilizing solution P of A'P + PA - P B R^-1 B' P + Q = 0.

    From the stable invariant subspace of the Hamiltonian matrix: P = U2 U1^-1.
    """
    n = a.shape[0]
    h = np.block([[a, -b @ np.linalg.solve(r, b.T)], [-q, -a.T]])
    eigvals, eigvecs = np.linalg.eig(h)
    stable = eigvecs[:, eigvals.real < 0]
    if stable.shape[1] != n:
        raise UsageError("the Hamiltonian has eigenvalues on the imaginary axis: no stabilizing P")
    p = np.real(stable[n:] @ np.linalg.inv(stable[:n]))
    return 0.5 * (p + p.T)


class LqrController:
    """A linear baseline: LQR on the model linearized about upright rest.

    State (phi_dot - phi_dot_ref, theta_dot, theta), like the H-infinity error; tau adds the
    friction feed-forward k phi_dot_ref that holds a steady wheel speed. The default weights
    are the H-infinity ones (Q = diag(w1s^2, w1r^2, w2r^2), R = 1), for a like-for-like baseline.
    """

    name = "lqr"

    def __init__(
        self,
        params: TwipParams | None = None,
        *,
        q_diag: tuple[float, float, float] = (0.16, 4.0, 225.0),
        r: float = 1.0,
    ):
        self.params = params if params is not None else TwipParams()
        a, b = linearized(self.params)
        a_m, b_m = np.array(a), np.array(b).reshape(3, 1)
        p = solve_care(a_m, b_m, np.diag(q_diag), np.array([[r]]))
        gains = (b_m.T @ p / r).ravel()
        self.gains: tuple[float, float, float] = (
            float(gains[0]),
            float(gains[1]),
            float(gains[2]),
        )
        self._terms = dict(zip(LQR_TERMS, self.gains, strict=True))

    def torque(
        self, theta: float, theta_dot: float, phi_dot: float, phi_dot_ref: float = 0.0
    ) -> float:
        """tau [N m] for both motors together, unsaturated."""
        k1, k2, k3 = self.gains
        return self.params.k * phi_dot_ref - (
            k1 * (phi_dot - phi_dot_ref) + k2 * theta_dot + k3 * theta
        )

    def evaluate(
        self, theta: float, theta_dot: float, phi_dot: float, phi_dot_ref: float = 0.0
    ) -> tuple[float, dict[str, float]]:
        """tau and the (constant) gains, for logging."""
        return self.torque(theta, theta_dot, phi_dot, phi_dot_ref), dict(self._terms)


CONTROLLERS = ("hinf", "lqr")


def hinf(params: TwipParams, rate_hz: float, **weights: float) -> HInfController:
    """The built-in ``hinf``: the paper's law, its options the weights (``w1s``... ``gamma``;
    defaults: the paper's tuning). The law is continuous-time: ``rate_hz`` does not enter."""
    return HInfController(params, HInfWeights(**weights))


def lqr(params: TwipParams, rate_hz: float, **options: Any) -> LqrController:
    """The built-in ``lqr``; options ``q_diag`` (three weights) and ``r``."""
    if "q_diag" in options:
        options["q_diag"] = tuple(options["q_diag"])
    return LqrController(params, **options)


def make_controller(
    name: str, params: TwipParams | None = None, weights: HInfWeights | None = None
) -> Evaluating:
    """The controller called ``name`` ("hinf" or "lqr"; the LQR ignores ``weights``)."""
    if name == "hinf":
        return HInfController(params, weights)
    if name == "lqr":
        return LqrController(params)
    raise UsageError(f"unknown controller {name!r}: choose one of {', '.join(CONTROLLERS)}")
