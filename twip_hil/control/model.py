"""The two-wheeled pendulum of Raffo et al. (2015): parameters, dynamics, integrator, actuator.

Coordinates q = (phi, theta): phi the wheel angle, theta the pendulum's inclination from
upright (positive in the direction that positive phi rolls the robot). The motor torque tau acts
on the wheels and, opposite, on the pendulum; the disturbance torque tau_p enters the same way
(eqs. 1-2). Everything on the simulation hot path is scalar ``math`` on plain floats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

State = tuple[float, float, float, float]
"""(phi_rad, theta_rad, phi_dot_rad_s, theta_dot_rad_s)"""

Matrix2 = tuple[tuple[float, float], tuple[float, float]]
Vector2 = tuple[float, float]
Vector3 = tuple[float, float, float]

GROUND_DEG = 100.0
"""The inclination at which the pendulum lies on the ground: the emulated robot's ground
contact, and where ``sim`` and ``sweep`` count a run as a fall."""

PLANT_STEP_S = 0.001
"""The longest RK4 step of the simulated plant: the control period is split into steps of at
most this."""


def control_steps(rate_hz: float) -> tuple[float, int, float]:
    """(period_s, substeps, dt_s): the control period and its split into equal plant steps of
    at most PLANT_STEP_S."""
    period_s = 1.0 / rate_hz
    substeps = max(1, math.ceil(period_s / PLANT_STEP_S - 1e-9))
    return period_s, substeps, period_s / substeps


FU = 1.0
FC = -1.0
"""The input coupling F = (Fu, Fc): tau drives the wheels forward and the pendulum backward."""


@dataclass(frozen=True)
class TwipParams:
    """Model parameters (Table 1) and actuator facts, SI units.

    m, l, Ip: pendulum mass [kg], centre-of-mass height above the axle [m], inertia [kg m^2];
    Mr, r, Ir: the two wheels' mass [kg], radius [m], inertia [kg m^2]; k: motor friction
    [N m s/rad]; g [m/s^2]. The actuator: a Maxon RE30 (12 V winding) behind a 66:1 planetary
    gear per wheel, 4 N m each. Table 1's "up to 4 N m" must be per motor: holding the pendulum
    statically at 76 degrees alone takes m g l sin(76 deg) = 5.1 N m.
    """

    m: float = 3.75
    Mr: float = 2.75
    l: float = 0.1435  # noqa: E741 - the paper's symbol
    r: float = 0.25
    Ip: float = 0.201
    Ir: float = 0.0421
    k: float = 0.00215
    g: float = 9.81
    kt_Nm_A: float = 0.0139
    gear: float = 66.0
    efficiency: float = 0.70
    motor_torque_limit_Nm: float = 4.0

    @cached_property
    def Muu(self) -> float:
        """Wheel-side inertia (Mr + m) r^2 + Ir [kg m^2]."""
        return (self.Mr + self.m) * self.r**2 + self.Ir

    @cached_property
    def Mcc(self) -> float:
        """Pendulum inertia about the axle m l^2 + Ip [kg m^2]."""
        return self.m * self.l**2 + self.Ip

    @cached_property
    def mlr(self) -> float:
        """Coupling amplitude m l r [kg m^2]: Muc = mlr cos(theta)."""
        return self.m * self.l * self.r

    @property
    def pair_torque_limit_Nm(self) -> float:
        """Limit on tau, the two motors together."""
        return 2.0 * self.motor_torque_limit_Nm

    @property
    def wheel_torque_per_A(self) -> float:
        """Wheel torque one motor gives per ampere [N m/A]: Kt x gear x efficiency."""
        return self.kt_Nm_A * self.gear * self.efficiency


# --- Eq. (3): the canonical form  M qdd + C qd + K + G = F (tau + tau_p) -------------------


class CanonicalForm(NamedTuple):
    M: Matrix2
    C: Matrix2
    K: Vector2
    G: Vector2
    F: Vector2


def canonical(p: TwipParams, theta: float, theta_dot: float, phi_dot: float) -> CanonicalForm:
    """The terms of eq. (3) at a state (phi does not appear: the model is invariant in it)."""
    Muc = p.mlr * math.cos(theta)
    Cuc = -p.mlr * math.sin(theta) * theta_dot
    return CanonicalForm(
        M=((p.Muu, Muc), (Muc, p.Mcc)),
        C=((0.0, Cuc), (0.0, 0.0)),
        K=(p.k * phi_dot, -p.k * phi_dot),
        G=(0.0, -p.m * p.g * p.l * math.sin(theta)),
        F=(FU, FC),
    )


# --- Eq. (4): the normalized form, TM (3), with a block-diagonal inertia -------------------


class NormalizedForm(NamedTuple):
    """Terms of eq. (4); Gamma_su = Bsu tau and Gamma_rc = Brc tau (Gamma = TM F tau).

    TMsc and TMru are the off-diagonal entries of TM: -Muc/Mcc and -Mcu/Muu.
    """

    Msu: float
    Mrc: float
    Csu: float
    Csc: float
    Cru: float
    Crc: float
    Ksu: float
    Krc: float
    Gsu: float
    Grc: float
    Bsu: float
    Brc: float
    TMsc: float
    TMru: float


def normalizer(p: TwipParams, theta: float) -> Matrix2:
    """TM(q) = [[1, -Muc/Mcc], [-Mcu/Muu, 1]], which block-diagonalizes M."""
    Muc = p.mlr * math.cos(theta)
    return ((1.0, -Muc / p.Mcc), (-Muc / p.Muu, 1.0))


def normalized(p: TwipParams, theta: float, theta_dot: float, phi_dot: float) -> NormalizedForm:
    """The closed forms of eq. (4) at a state."""
    s = math.sin(theta)
    c = math.cos(theta)
    Muc = p.mlr * c
    uc = Muc / p.Mcc  # Muc Mcc^-1
    cu = Muc / p.Muu  # Mcu Muu^-1
    k_phi_dot = p.k * phi_dot
    return NormalizedForm(
        Msu=p.Muu - Muc * uc,
        Mrc=p.Mcc - Muc * cu,
        Csu=0.0,
        Csc=-p.mlr * s * theta_dot,
        Cru=0.0,
        Crc=p.mlr * p.mlr * s * c * theta_dot / p.Muu,
        Ksu=k_phi_dot * (1.0 + uc),
        Krc=-k_phi_dot * (1.0 + cu),
        Gsu=(p.m * p.l) ** 2 * p.g * p.r * s * c / p.Mcc,
        Grc=-p.m * p.g * p.l * s,
        Bsu=1.0 + uc,
        Brc=-(1.0 + cu),
        TMsc=-uc,
        TMru=-cu,
    )


def linearized(p: TwipParams) -> tuple[tuple[Vector3, Vector3, Vector3], Vector3]:
    """(A, B) of the model linearized about upright rest, state (phi_dot, theta_dot, theta).

    phi itself is left out: nothing in the dynamics depends on it.
    """
    det = p.Muu * p.Mcc - p.mlr * p.mlr
    mgl = p.m * p.g * p.l
    bu = (p.Mcc + p.mlr) / det  # phi_dd per unit of (tau - k phi_dot)
    bc = -(p.Muu + p.mlr) / det  # theta_dd per unit of (tau - k phi_dot)
    A = (
        (-p.k * bu, 0.0, -p.mlr * mgl / det),
        (-p.k * bc, 0.0, p.Muu * mgl / det),
        (0.0, 1.0, 0.0),
    )
    return A, (bu, bc, 0.0)


# --- Equations of motion and integrator -----------------------------------------------------


def accelerations(
    p: TwipParams,
    theta: float,
    theta_dot: float,
    phi_dot: float,
    tau_Nm: float,
    tau_push_Nm: float,
) -> tuple[float, float]:
    """(phi_dd, theta_dd) from eqs. (1)-(2): the 2x2 inertia solved in closed form."""
    s = math.sin(theta)
    Muc = p.mlr * math.cos(theta)
    drive = tau_Nm + tau_push_Nm - p.k * phi_dot
    rhs_u = drive + p.mlr * s * theta_dot * theta_dot
    rhs_c = -drive + p.m * p.g * p.l * s
    det = p.Muu * p.Mcc - Muc * Muc
    return (p.Mcc * rhs_u - Muc * rhs_c) / det, (p.Muu * rhs_c - Muc * rhs_u) / det


def rk4_step(p: TwipParams, state: State, tau_Nm: float, tau_push_Nm: float, dt_s: float) -> State:
    """One classical Runge-Kutta step with the torques held constant over it."""
    phi, theta, phi_dot, theta_dot = state
    h = 0.5 * dt_s

    a1, b1 = accelerations(p, theta, theta_dot, phi_dot, tau_Nm, tau_push_Nm)
    th2, pd2, td2 = theta + h * theta_dot, phi_dot + h * a1, theta_dot + h * b1
    a2, b2 = accelerations(p, th2, td2, pd2, tau_Nm, tau_push_Nm)
    th3, pd3, td3 = theta + h * td2, phi_dot + h * a2, theta_dot + h * b2
    a3, b3 = accelerations(p, th3, td3, pd3, tau_Nm, tau_push_Nm)
    th4, pd4, td4 = theta + dt_s * td3, phi_dot + dt_s * a3, theta_dot + dt_s * b3
    a4, b4 = accelerations(p, th4, td4, pd4, tau_Nm, tau_push_Nm)

    w = dt_s / 6.0
    return (
        phi + w * (phi_dot + 2.0 * pd2 + 2.0 * pd3 + pd4),
        theta + w * (theta_dot + 2.0 * td2 + 2.0 * td3 + td4),
        phi_dot + w * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
        theta_dot + w * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
    )


def energy_J(p: TwipParams, state: State) -> float:
    """Kinetic plus potential energy (pendulum mass at height l cos theta above the axle).

    Its rate equals the power of tau + tau_p - k phi_dot on the relative rotation
    phi_dot - theta_dot, so it is constant when the plant is unforced and frictionless.
    """
    _, theta, phi_dot, theta_dot = state
    Muc = p.mlr * math.cos(theta)
    kinetic = 0.5 * (p.Muu * phi_dot**2 + 2.0 * Muc * phi_dot * theta_dot + p.Mcc * theta_dot**2)
    return kinetic + p.m * p.g * p.l * math.cos(theta)


# --- Actuator -------------------------------------------------------------------------------


def saturate(p: TwipParams, tau_Nm: float) -> float:
    """The torque the motor pair can deliver: tau clipped to +-pair_torque_limit_Nm."""
    limit = p.pair_torque_limit_Nm
    return max(-limit, min(limit, tau_Nm))
