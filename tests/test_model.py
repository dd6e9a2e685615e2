import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twip_hil.control.model import (
    TwipParams,
    accelerations,
    canonical,
    energy_J,
    linearized,
    normalized,
    normalizer,
    rk4_step,
    saturate,
)

P = TwipParams()
angles = st.floats(-1.75, 1.75)
rates = st.floats(-20.0, 20.0)
torques = st.floats(-50.0, 50.0)


def test_defaults_are_table_1_and_the_actuator():
    assert (P.m, P.Mr, P.l, P.r, P.Ip, P.Ir, P.k, P.g) == (
        3.75,
        2.75,
        0.1435,
        0.25,
        0.201,
        0.0421,
        0.00215,
        9.81,
    )
    assert P.pair_torque_limit_Nm == 8.0
    assert P.wheel_torque_per_A == pytest.approx(0.0139 * 66 * 0.70)
    # "up to 4 N m" cannot be for the pair: the static hold at 76 degrees needs more.
    assert P.m * P.g * P.l * math.sin(math.radians(76)) == pytest.approx(5.12, abs=0.01)


def test_params_are_frozen_and_replaceable():
    with pytest.raises(dataclasses.FrozenInstanceError):
        P.m = 1.0  # type: ignore[misc]
    heavier = dataclasses.replace(P, m=5.0)
    assert heavier.Mcc == pytest.approx(5.0 * 0.1435**2 + 0.201)
    assert P.Mcc == pytest.approx(3.75 * 0.1435**2 + 0.201)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(angles, rates, rates, torques)
def test_normalized_form_is_tm_times_canonical(theta, theta_dot, phi_dot, tau):
    c = canonical(P, theta, theta_dot, phi_dot)
    tm = np.array(normalizer(P, theta))
    n = normalized(P, theta, theta_dot, phi_dot)
    m_bar = tm @ np.array(c.M)
    assert m_bar[0, 1] == pytest.approx(0.0, abs=1e-15)
    assert m_bar[1, 0] == pytest.approx(0.0, abs=1e-15)
    np.testing.assert_allclose(np.diag(m_bar), [n.Msu, n.Mrc], rtol=1e-12)
    np.testing.assert_allclose(
        tm @ np.array(c.C), [[n.Csu, n.Csc], [n.Cru, n.Crc]], rtol=1e-12, atol=1e-15
    )
    np.testing.assert_allclose(tm @ np.array(c.K), [n.Ksu, n.Krc], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(tm @ np.array(c.G), [n.Gsu, n.Grc], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(
        tm @ np.array(c.F) * tau, [n.Bsu * tau, n.Brc * tau], rtol=1e-12, atol=1e-15
    )
    np.testing.assert_allclose(tm, [[1.0, n.TMsc], [n.TMru, 1.0]], rtol=1e-15)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(angles, rates, rates, torques, torques)
def test_accelerations_satisfy_eqs_1_and_2(theta, theta_dot, phi_dot, tau, tau_p):
    phi_dd, theta_dd = accelerations(P, theta, theta_dot, phi_dot, tau, tau_p)
    s, c = math.sin(theta), math.cos(theta)
    eq1 = P.Muu * phi_dd + P.mlr * theta_dd * c - P.mlr * theta_dot**2 * s
    eq2 = P.Mcc * theta_dd + P.mlr * phi_dd * c - P.m * P.g * P.l * s
    scale = 1.0 + abs(tau) + abs(tau_p) + P.mlr * theta_dot**2 + P.Mcc * abs(theta_dd)
    assert eq1 == pytest.approx(tau + tau_p - P.k * phi_dot, abs=1e-12 * scale)
    assert eq2 == pytest.approx(-tau - tau_p + P.k * phi_dot, abs=1e-12 * scale)


def test_the_upright_rest_is_an_equilibrium_and_unstable():
    assert rk4_step(P, (0.3, 0.0, 0.0, 0.0), 0.0, 0.0, 0.001) == (0.3, 0.0, 0.0, 0.0)
    _, theta_dd = accelerations(P, 0.01, 0.0, 0.0, 0.0, 0.0)
    assert theta_dd > 0  # gravity tips it further over


def test_positive_torque_drives_wheels_forward_and_pendulum_back():
    phi_dd, theta_dd = accelerations(P, 0.0, 0.0, 0.0, 1.0, 0.0)
    assert phi_dd > 0 > theta_dd


def _drift(params, state, dt_s, duration_s):
    e0 = energy_J(params, state)
    worst = 0.0
    for _ in range(round(duration_s / dt_s)):
        state = rk4_step(params, state, 0.0, 0.0, dt_s)
        worst = max(worst, abs(energy_J(params, state) - e0))
    return worst


def test_energy_is_conserved_unforced_without_friction():
    frictionless = dataclasses.replace(P, k=0.0)
    start = (0.0, math.radians(40), 2.0, -1.0)
    coarse = _drift(frictionless, start, 0.002, 3.0)
    fine = _drift(frictionless, start, 0.001, 3.0)
    assert fine < 1e-9 * energy_J(frictionless, start)
    assert coarse / fine > 10  # fourth order: halving the step divides the error by ~16


def test_energy_rate_is_the_power_on_the_relative_rotation():
    state = (0.0, 0.4, 1.5, -0.7)
    tau, tau_p, dt = 2.0, 1.0, 1e-5
    after = rk4_step(P, state, tau, tau_p, dt)
    mid = [(a + b) / 2 for a, b in zip(state, after, strict=True)]
    power = (tau + tau_p - P.k * mid[2]) * (mid[2] - mid[3])
    assert (energy_J(P, after) - energy_J(P, state)) / dt == pytest.approx(power, rel=1e-6)


def test_linearized_model_is_the_jacobian_at_rest():
    a, b = linearized(P)
    h = 1e-6

    def f(phi_dot, theta_dot, theta, tau):
        phi_dd, theta_dd = accelerations(P, theta, theta_dot, phi_dot, tau, 0.0)
        return np.array([phi_dd, theta_dd, theta_dot])

    base = np.zeros(4)
    jac = np.column_stack([(f(*(base + h * e)) - f(*(base - h * e))) / (2 * h) for e in np.eye(4)])
    np.testing.assert_allclose(jac[:, :3], np.array(a), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(jac[:, 3], np.array(b), rtol=1e-6, atol=1e-9)


def test_saturate_clips_at_the_pair_limit():
    assert saturate(P, 12.0) == 8.0
    assert saturate(P, -12.0) == -8.0
    assert saturate(P, 3.5) == 3.5
    assert saturate(dataclasses.replace(P, motor_torque_limit_Nm=1.0), 3.5) == 2.0
