"""The batch simulator against the scalar one: the same runs, sample by sample."""

import math

import numpy as np
import pytest

from protocols.gx1 import ANGLE_RAD_PER_COUNT
from twip_hil.control.batch import (
    BatchHInf,
    BatchLqr,
    BatchPlant,
    BatchRuns,
    simulate_batch,
)
from twip_hil.control.controller import HInfController, HInfWeights, LqrController
from twip_hil.control.model import TwipParams, control_steps, rk4_step, saturate
from twip_hil.record.summary import SETTLED_DEG
from twip_hil.sim import Push, SimConfig, simulate

NOMINAL = TwipParams()
TILT_RAD = math.radians(100.0)
DURATION_S = 6.0

# (plant, theta0_deg, push or None, weights): saturation, pushes, plant errors, falls
CASES = [
    (TwipParams(), 76.0, None, HInfWeights()),
    (TwipParams(m=3.75 * 1.3, l=0.1435 * 0.8, k=0.004), 45.0, Push(2.0, 9.0, 0.3), HInfWeights()),
    (TwipParams(motor_torque_limit_Nm=2.0, Ip=0.25, r=0.27), 55.0, None, HInfWeights()),
    (TwipParams(motor_torque_limit_Nm=1.0), 70.0, None, HInfWeights()),  # falls
    (TwipParams(Mr=2.2, Ir=0.05), -30.0, Push(1.0, -14.0, 0.2), HInfWeights(w2r=10.0, gamma=3.0)),
    (TwipParams(), 20.0, Push(0.5, 30.0, 0.5), HInfWeights()),  # pushed over
]


def runs_for(theta0_deg, pushes, **extra):
    n = len(theta0_deg)
    fields = {
        "theta0_rad": np.radians(theta0_deg),
        "theta_dot0_rad_s": np.zeros(n),
        "phi_dot0_rad_s": np.zeros(n),
        "phi_dot_ref_rad_s": np.zeros(n),
        "push_Nm": np.array([p.torque_Nm if p else 0.0 for p in pushes]),
        "push_start_s": np.array([p.start_s if p else 0.0 for p in pushes]),
        "push_duration_s": np.array([p.duration_s if p else 1.0 for p in pushes]),
        "delay_s": np.zeros(n),
        "gyro_noise_rad_s": np.zeros(n),
        "noise_seed": np.zeros(n, dtype=np.uint64),
        "quantize": np.zeros(n, dtype=bool),
    }
    fields.update({k: np.asarray(v) for k, v in extra.items()})
    return BatchRuns(**fields)


def scalar_states(trace):
    return np.array([trace.phi_rad, trace.theta_rad, trace.phi_dot_rad_s, trace.theta_dot_rad_s]).T


@pytest.mark.parametrize("controller", ["hinf", "lqr"])
def test_every_sample_of_a_batch_follows_the_scalar_simulation(controller):
    plants, theta0, pushes, weights = zip(*CASES, strict=True)
    batch_controller = BatchHInf(NOMINAL, weights) if controller == "hinf" else BatchLqr(NOMINAL)
    result = simulate_batch(
        BatchPlant(plants),
        batch_controller,
        runs_for(theta0, pushes),
        rate_hz=100.0,
        duration_s=DURATION_S,
        tilt_limit_rad=TILT_RAD,
        record=True,
    )
    falls = settled = 0
    for i, (plant, theta0_deg, push, w) in enumerate(CASES):
        law = HInfController(NOMINAL, w) if controller == "hinf" else LqrController(NOMINAL)
        config = SimConfig(
            theta0_deg=theta0_deg,
            duration_s=DURATION_S,
            pushes=(push,) if push else (),
            controller=controller,
        )
        trace = simulate(plant, law, config)
        expected = scalar_states(trace)
        got = result.trajectory[: len(expected), i]
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
        assert np.isnan(result.trajectory[len(expected) :, i]).all()
        assert result.fell[i] == (trace.fault is not None)
        assert result.cycles_run[i] == len(trace.t_s)
        falls += trace.fault is not None

        tau = np.array(trace.tau_Nm)
        saturated = np.mean(tau != np.array(trace.tau_asked_Nm))
        assert result.saturated_fraction[i] == pytest.approx(saturated)
        assert result.peak_abs_tau_Nm[i] == pytest.approx(np.max(np.abs(tau)))
        assert result.phi_dot_final_rad_s[i] == pytest.approx(trace.phi_dot_rad_s[-1])
        theta = np.array(trace.theta_rad)
        if trace.fault is None:
            assert result.max_abs_theta_rad[i] == pytest.approx(np.max(np.abs(theta)))
            outside = np.flatnonzero(np.abs(theta) >= math.radians(SETTLED_DEG))
            tail = slice(len(theta) - round(0.2 * len(theta)), None)
            rms = math.sqrt(np.mean(theta[tail] ** 2))
            assert result.tail_rms_theta_rad[i] == pytest.approx(rms)
            if len(outside) and outside[-1] == len(theta) - 1:  # still outside at the end
                assert np.isnan(result.settling_time_s[i]) and not result.recovered[i]
                continue
            settle = trace.t_s[outside[-1] + 1] if len(outside) else 0.0
            assert result.settling_time_s[i] == pytest.approx(settle)
            assert result.recovered[i]
            settled += 1
        else:
            assert result.max_abs_theta_rad[i] >= TILT_RAD
            assert not result.recovered[i] and np.isnan(result.tail_rms_theta_rad[i])
    assert falls >= 2 and settled >= 1 and result.saturated_fraction.max() > 0


def reference_with_sensors(plant, theta0, theta_dot0, phi_dot0, delay_steps, quantize, noise):
    """A scalar loop of its own for what ``simulate`` does not model: late, quantized and
    noisy measurements, and a start that is not at rest."""
    law = HInfController(NOMINAL)
    _, substeps, dt_s = control_steps(100.0)
    state = (0.0, math.radians(theta0), phi_dot0, theta_dot0)
    history = [state]  # the state after every plant step
    states = []
    for cycle in range(len(noise)):
        states.append(state)
        _, theta, phi_dot, theta_dot = history[max(0, len(history) - 1 - delay_steps)]
        if quantize:
            theta = round(theta / ANGLE_RAD_PER_COUNT) * ANGLE_RAD_PER_COUNT
        tau = saturate(plant, law.torque(theta, theta_dot + noise[cycle], phi_dot))
        for _ in range(substeps):
            state = rk4_step(plant, state, tau, 0.0, dt_s)
            history.append(state)
    return np.array(states)


def test_delay_quantization_noise_and_initial_rates_follow_a_scalar_reference():
    cycles = 300
    cases = [  # theta0, theta_dot0, phi_dot0, delay_ms, quantize, gyro_noise
        (30.0, 0.0, 0.0, 7.0, False, 0.0),
        (10.0, 0.5, -1.0, 0.0, True, 0.0),
        (40.0, -0.3, 0.2, 23.0, True, 0.02),
        (5.0, 0.0, 0.0, 0.0, False, 0.05),
    ]
    theta0, theta_dot0, phi_dot0, delay_ms, quantize, noise_std = map(
        np.array, zip(*cases, strict=True)
    )
    seeds = np.arange(len(cases), dtype=np.uint64) + 11
    plants = [TwipParams(m=4.0), TwipParams(), TwipParams(l=0.16), TwipParams(k=0.003)]
    result = simulate_batch(
        BatchPlant(plants),
        BatchHInf(NOMINAL, [HInfWeights()] * len(cases)),
        runs_for(
            theta0,
            [None] * len(cases),
            theta_dot0_rad_s=theta_dot0,
            phi_dot0_rad_s=phi_dot0,
            delay_s=delay_ms * 1e-3,
            quantize=quantize,
            gyro_noise_rad_s=noise_std,
            noise_seed=seeds,
        ),
        rate_hz=100.0,
        duration_s=cycles / 100.0,
        tilt_limit_rad=TILT_RAD,
        record=True,
    )
    for i, plant in enumerate(plants):
        noise = noise_std[i] * np.random.default_rng(int(seeds[i])).standard_normal(cycles)
        expected = reference_with_sensors(
            plant,
            theta0[i],
            theta_dot0[i],
            phi_dot0[i],
            round(delay_ms[i]),
            quantize[i],
            noise if noise_std[i] > 0 else np.zeros(cycles),
        )
        np.testing.assert_allclose(result.trajectory[:, i], expected, rtol=0, atol=1e-9)
    assert result.recovered.all()


def test_sensor_effects_change_the_run():
    """The reference test above must not pass by ignoring the sensors: each changes theta."""
    n = 4
    result = simulate_batch(
        BatchPlant([NOMINAL] * n),
        BatchHInf(NOMINAL, [HInfWeights()] * n),
        runs_for(
            [30.0] * n,
            [None] * n,
            delay_s=[0.0, 0.02, 0.0, 0.0],
            quantize=[False, False, True, False],
            gyro_noise_rad_s=[0.0, 0.0, 0.0, 0.05],
            noise_seed=np.arange(n, dtype=np.uint64),
        ),
        rate_hz=100.0,
        duration_s=2.0,
        tilt_limit_rad=TILT_RAD,
        record=True,
    )
    clean = result.trajectory[:, 0, 1]
    for i in (1, 2, 3):
        assert np.max(np.abs(result.trajectory[:, i, 1] - clean)) > 1e-7
