"""The closed-form H-infinity law against the paper's general matrix formulas."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twip_hil.control.controller import (
    HINF_TERMS,
    HInfController,
    HInfWeights,
    LqrController,
    make_controller,
    solve_care,
)
from twip_hil.control.model import TwipParams, canonical, linearized, normalizer

P = TwipParams()
W = HInfWeights()


def riccati_scalar(q: float, r: float, gamma: float) -> float:
    """The positive T of q + T^2/gamma^2 - T^2/r = 0 (eqs. 36-38 with S = 0), by root finding."""
    roots = np.roots([1.0 / gamma**2 - 1.0 / r, 0.0, q])
    return float(max(roots.real))


def reference_law(params, weights, theta, theta_dot, phi_dot, phi_dot_ref, qdd_any):
    """tau, Gamma, control accelerations and gains from eqs. (7)-(16), (40)-(42) in matrices.

    ``qdd_any`` is any acceleration: eq. (16) must not depend on it (Remark 4).
    """
    c = canonical(params, theta, theta_dot, phi_dot)
    m, cc, k, g = (np.array(v) for v in (c.M, c.C, c.K, c.G))
    tm = np.array(normalizer(params, theta))
    m_bar, c_bar, k_bar, g_bar = tm @ m, tm @ cc, tm @ k, tm @ g
    w = weights
    rho = riccati_scalar(w.w1s**2, w.wus**2, w.gamma)
    nu = riccati_scalar(w.w1r**2, w.wur**2, w.gamma)
    mu = riccati_scalar(w.w2r**2, w.wur**2, w.gamma)
    t_o = np.array([[rho, 0, 0], [0, nu, mu], [0, 0, 1.0]])
    t = t_o[:2]
    t_c = np.diag([rho, nu])
    r = np.diag([w.wus**2, w.wur**2])
    x = np.array([phi_dot - phi_dot_ref, theta_dot, theta])
    qd = np.array([phi_dot, theta_dot])

    u_bar = -tm @ np.linalg.solve(r, t @ x)  # (40)
    x_dot = np.array([qdd_any[0], qdd_any[1], theta_dot])  # reference accelerations zero
    t_c_inv = np.linalg.inv(t_c)
    gamma_16 = (
        m_bar @ qdd_any
        + c_bar @ qd
        + k_bar
        + g_bar
        - t_c_inv @ (m_bar @ t @ x_dot + c_bar @ t @ x)
        + t_c_inv @ u_bar
    )

    # (41): the acceleration for which M-bar T x_dot + C-bar T x = u-bar, as a map of x
    gain = t_c_inv @ (
        np.linalg.solve(m_bar, (c_bar + tm @ np.linalg.inv(r)) @ t)
        + np.array([[0, 0, 0], [0, mu, 0]])
    )
    qdd_cont = -gain @ x

    (muu, muc), (mcu, mcc) = c.M
    fc = c.F[1]
    tau = (gamma_16[1] + mcu / muu * gamma_16[0]) / (fc * (1 - mcu / muu * muc / mcc))  # (42)
    return tau, gamma_16, qdd_cont, gain


weights_st = st.builds(
    lambda w1s, w1r, w2r, wus, wur, extra: HInfWeights(
        w1s, w1r, w2r, wus, wur, max(wus, wur) + extra
    ),
    st.floats(0.05, 5),
    st.floats(0.05, 5),
    st.floats(0.05, 30),
    st.floats(0.05, 2),
    st.floats(0.05, 2),
    st.floats(0.05, 10),
)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    theta=st.floats(-1.75, 1.75),
    theta_dot=st.floats(-10, 10),
    phi_dot=st.floats(-30, 30),
    phi_dot_ref=st.floats(-5, 5),
    qdd=st.tuples(st.floats(-100, 100), st.floats(-100, 100)),
    weights=st.one_of(st.just(W), weights_st),
)
def test_closed_form_matches_the_general_matrix_formulas(
    theta, theta_dot, phi_dot, phi_dot_ref, qdd, weights
):
    ctrl = HInfController(P, weights)
    tau, terms = ctrl.evaluate(theta, theta_dot, phi_dot, phi_dot_ref)
    ref_tau, ref_gamma, ref_qdd, ref_gain = reference_law(
        P, weights, theta, theta_dot, phi_dot, phi_dot_ref, np.array(qdd)
    )

    def close(a, b, scale):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-9 * scale)

    gains = ("KDsu", "KDsc", "KPsc", "KDru", "KDrc", "KPrc")
    for name, value in zip(gains, ref_gain.ravel(), strict=True):
        close(terms[name], value, 1e-3 * np.abs(ref_gain).max())
    x = np.array([phi_dot - phi_dot_ref, theta_dot, theta])
    acc_scale = np.abs(ref_gain).max() * np.abs(x).sum() + 1e-9
    close(terms["phi_dd_rad_s2"], ref_qdd[0], acc_scale)
    close(terms["theta_dd_rad_s2"], ref_qdd[1], acc_scale)
    gamma_scale = P.Muu * acc_scale + np.abs(ref_gamma).max() + 1.0
    close(terms["Gamma_su_Nm"], ref_gamma[0], gamma_scale)
    close(terms["Gamma_rc_Nm"], ref_gamma[1], gamma_scale)
    close(tau, ref_tau, gamma_scale)


def test_gains_match_the_printed_closed_forms():
    """The particular gains printed before section 5, spelled out in the model parameters."""
    theta, theta_dot = 0.9, -1.3
    _, terms = HInfController(P, W).evaluate(theta, theta_dot, 0.2)
    m, l, r, mr, ip, ir = P.m, P.l, P.r, P.Mr, P.Ip, P.Ir  # noqa: E741
    muu, mcc = (mr + m) * r**2 + ir, m * l**2 + ip
    c, s = math.cos(theta), math.sin(theta)
    msu = muu - (m * l * r * c) ** 2 / mcc
    mrc = mcc - (m * l * r * c) ** 2 / muu
    g, wus, wur = W.gamma, W.wus, W.wur
    ratio_s = math.sqrt(g**2 - wus**2) / (wus * W.w1s)
    ratio_r = math.sqrt(g**2 - wur**2) / (wur * W.w1r)
    stab = -m * l * r * s * theta_dot - m * l * r * c / mcc / wur**2
    reg = (m * l * r) ** 2 * s * c * theta_dot / muu + 1 / wur**2
    assert terms["KDsu"] == pytest.approx(1 / msu / wus**2, rel=1e-12)
    assert terms["KDsc"] == pytest.approx(
        stab / msu * wur * W.w1r / math.sqrt(g**2 - wur**2) * ratio_s, rel=1e-12
    )
    assert terms["KPsc"] == pytest.approx(
        stab / msu * wur * W.w2r / math.sqrt(g**2 - wur**2) * ratio_s, rel=1e-12
    )
    assert terms["KDru"] == pytest.approx(
        -(m * l * r * c) / muu / wus**2 / mrc * wus * W.w1s / math.sqrt(g**2 - wus**2) * ratio_r,
        rel=1e-12,
    )
    assert terms["KDrc"] == pytest.approx(W.w2r / W.w1r + reg / mrc, rel=1e-12)
    assert terms["KPrc"] == pytest.approx(W.w2r / W.w1r * reg / mrc, rel=1e-12)


def test_weights_solve_their_riccati_equations():
    for t, q, r in ((W.rho, W.w1s, W.wus), (W.nu, W.w1r, W.wur), (W.mu, W.w2r, W.wur)):
        assert q**2 + t**2 / W.gamma**2 - t**2 / r**2 == pytest.approx(0.0, abs=1e-12)
    assert W.K + W.nu * W.mu / W.gamma**2 - W.nu * W.mu / W.wur**2 == pytest.approx(0, abs=1e-9)
    assert W.K > 0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"gamma": 0.35}, "gamma must exceed"),
        ({"gamma": 0.3}, "gamma must exceed"),
        ({"wus": 6.0}, "gamma must exceed"),
        ({"w1r": 0.0}, "w1r must be a positive"),
        ({"wur": -0.35}, "wur must be a positive"),
        ({"gamma": math.nan}, "gamma must be a positive"),
        ({"w2r": math.inf}, "w2r must be a positive"),
    ],
)
def test_weights_are_validated(change, message):
    with pytest.raises(ValueError, match=message):
        HInfWeights(**change)


def test_torque_and_evaluate_agree_and_name_every_term():
    ctrl = HInfController()
    tau, terms = ctrl.evaluate(0.3, -0.5, 2.0, 1.0)
    assert tau == ctrl.torque(0.3, -0.5, 2.0, phi_dot_ref=1.0)
    assert tuple(terms) == HINF_TERMS
    assert all(isinstance(v, float) for v in terms.values())


@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.floats(-1.7, 1.7), st.floats(-10, 10), st.floats(-30, 30))
def test_law_is_odd_in_the_state(theta, theta_dot, phi_dot):
    ctrl = HInfController()
    assert ctrl.torque(-theta, -theta_dot, -phi_dot) == pytest.approx(
        -ctrl.torque(theta, theta_dot, phi_dot), rel=1e-12, abs=1e-12
    )


def _closed_loop_matrix(ctrl):
    a, b = (np.array(m) for m in linearized(P))
    h = 1e-7
    k = [(ctrl.torque(*_args(h * e)) - ctrl.torque(*_args(-h * e))) / (2 * h) for e in np.eye(3)]
    return a + np.outer(b, k)


def _args(s):
    phi_dot, theta_dot, theta = s
    return theta, theta_dot, phi_dot


def test_hinf_stabilizes_the_linearized_plant():
    assert HInfController().torque(0.0, 0.0, 0.0) == 0.0
    assert np.linalg.eigvals(_closed_loop_matrix(HInfController())).real.max() < 0


def test_lqr_gains_solve_the_care_and_stabilize():
    a, b = (np.array(m) for m in linearized(P))
    b = b.reshape(3, 1)
    q, r = np.diag([0.16, 4.0, 225.0]), np.array([[1.0]])
    p = solve_care(a, b, q, r)
    residual = a.T @ p + p @ a - p @ b @ np.linalg.solve(r, b.T) @ p + q
    assert np.abs(residual).max() < 1e-9 * np.abs(p).max()
    assert np.all(np.linalg.eigvalsh(p) > 0)
    lqr = LqrController(P)
    np.testing.assert_allclose(lqr.gains, (b.T @ p).ravel(), rtol=1e-12)
    assert np.linalg.eigvals(_closed_loop_matrix(lqr)).real.max() < 0


def test_lqr_holds_a_wheel_speed_against_friction():
    lqr = LqrController(P)
    assert lqr.torque(0.0, 0.0, 2.0, phi_dot_ref=2.0) == pytest.approx(P.k * 2.0)
    tau, terms = lqr.evaluate(0.1, 0.0, 0.0)
    assert set(terms) == {"k_phi_dot", "k_theta_dot", "k_theta"}
    assert tau == pytest.approx(-terms["k_theta"] * 0.1)


def test_solve_care_rejects_an_unstabilizable_pair():
    with pytest.raises(ValueError, match="no stabilizing"):
        solve_care(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.eye(1))


def test_make_controller():
    assert isinstance(make_controller("hinf", P, W), HInfController)
    assert isinstance(make_controller("lqr", P, W), LqrController)
    assert make_controller("hinf", P, HInfWeights(gamma=7.0)).weights.gamma == 7.0
    with pytest.raises(ValueError, match="unknown controller 'pid'"):
        make_controller("pid", P, W)
