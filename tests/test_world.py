import math
import time

import pytest

from fakes.world import GROUND_THETA_RAD, MAX_LAG_S, World
from twip_hil.clock import RealClock, SimClock

pytestmark = pytest.mark.timeout(20)


def pendulum_step(state, tau_Nm, tau_push_Nm, dt_s):
    """A stand-in plant: an inverted pendulum the wheel torque pushes backwards."""
    phi, theta, phi_dot, theta_dot = state
    theta_ddot = 20.0 * math.sin(theta) - 5.0 * tau_Nm + 5.0 * tau_push_Nm
    phi_ddot = 10.0 * tau_Nm
    phi_dot += phi_ddot * dt_s
    theta_dot += theta_ddot * dt_s
    return (phi + phi_dot * dt_s, theta + theta_dot * dt_s, phi_dot, theta_dot)


class ConstantTorque:
    def __init__(self, torque_Nm):
        self.torque = torque_Nm
        self.calls = []

    def torque_Nm(self, t_s, dt_s, snap):
        self.calls.append((t_s, dt_s, snap.t_s))
        return self.torque


class SettableClock:
    """A real-time-looking clock (simulated=False) whose time the test sets."""

    simulated = False

    def __init__(self):
        self.t_s = 100.0

    def now(self):
        return self.t_s


def wait_until(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.001)


def run_sim(increments_s, theta0=0.05):
    clock = SimClock()
    world = World(pendulum_step, clock, (0.0, theta0, 0.0, 0.0))
    world.add_actuator(ConstantTorque(0.2))
    world.schedule_push(0.05, -1.0, 0.02)
    world.start()
    t = 0.0
    for inc in increments_s:
        t += inc
        clock.sleep_until(t)
    return world.snapshot()


def test_sim_world_is_deterministic_whatever_the_increments():
    a = run_sim([0.001] * 200)
    b = run_sim([0.01] * 20)
    c = run_sim([0.2])
    assert a == b == c
    assert a.t_s == pytest.approx(0.2)
    assert a.theta_rad != 0.05


def test_advance_integrates_whole_steps_only():
    clock = SimClock()
    world = World(pendulum_step, clock, (0.0, 0.1, 0.0, 0.0))
    world.advance_to(0.0105)
    assert world.snapshot().t_s == pytest.approx(0.010)
    world.advance_to(0.0109)
    assert world.snapshot().t_s == pytest.approx(0.010)
    world.advance_to(0.011)
    assert world.snapshot().t_s == pytest.approx(0.011)


def test_actuator_torques_sum_and_each_is_called_once_per_step():
    clock = SimClock()
    world = World(pendulum_step, clock, (0.0, 0.0, 0.0, 0.0))
    left, right = ConstantTorque(0.3), ConstantTorque(-0.1)
    world.add_actuator(left)
    world.add_actuator(right)
    world.advance_to(0.005)
    snap = world.snapshot()
    assert snap.tau_Nm == pytest.approx(0.2)
    assert snap.phi_dot_rad_s == pytest.approx(5 * 0.001 * 10.0 * 0.2)
    for actuator in (left, right):
        assert [round(t, 6) for t, _, _ in actuator.calls] == [0.0, 0.001, 0.002, 0.003, 0.004]
        assert all(dt == 0.001 and snap_t == pytest.approx(t) for t, dt, snap_t in actuator.calls)


def test_push_acts_only_in_its_window():
    clock = SimClock()
    world = World(pendulum_step, clock, (0.0, 0.0, 0.0, 0.0))
    world.schedule_push(0.010, 2.0, 0.005)
    pushes = []
    for k in range(1, 31):
        world.advance_to(k * 0.001)
        pushes.append(world.snapshot().tau_push_Nm)
    assert pushes.count(2.0) == 5
    assert pushes[10:15] == [2.0] * 5  # steps starting at 10..14 ms
    assert set(pushes[:10] + pushes[15:]) == {0.0}
    assert world.snapshot().theta_dot_rad_s > 0.0  # pushed forward from upright


def test_fallen_pendulum_lies_on_the_ground():
    clock = SimClock()
    world = World(pendulum_step, clock, (0.0, 1.0, 0.0, 0.0))
    world.advance_to(3.0)
    snap = world.snapshot()
    assert snap.theta_rad == GROUND_THETA_RAD
    assert snap.theta_dot_rad_s == 0.0
    backwards = World(pendulum_step, clock, (0.0, -1.0, 0.0, 0.0))
    backwards.advance_to(3.0)
    assert backwards.snapshot().theta_rad == -GROUND_THETA_RAD


def test_the_ground_lies_where_the_world_is_told():
    # Another robot's ground: 99.992 deg, which a 3DM-GX1 reads one count below 100 deg.
    ground = math.radians(99.992)
    world = World(pendulum_step, SimClock(), (0.0, -1.0, 0.0, 0.0), ground_theta_rad=ground)
    world.advance_to(3.0)
    assert world.snapshot().theta_rad == -ground
    with pytest.raises(ValueError, match="ground_theta_rad"):
        World(pendulum_step, SimClock(), (0.0, 0.0, 0.0, 0.0), ground_theta_rad=0.0)


def test_pendulum_can_be_lifted_off_the_ground():
    clock = SimClock()
    world = World(pendulum_step, clock, (0.0, GROUND_THETA_RAD, 0.0, 0.0))
    world.add_actuator(ConstantTorque(10.0))  # 50 rad/s^2 back against 20 sin(100 deg)
    world.advance_to(0.1)
    snap = world.snapshot()
    assert snap.theta_rad < GROUND_THETA_RAD
    assert snap.theta_dot_rad_s < 0.0


def test_sim_world_stops_following_the_clock_after_stop():
    clock = SimClock()
    world = World(pendulum_step, clock, (0.0, 0.1, 0.0, 0.0))
    world.start()
    clock.sleep_until(0.1)
    world.stop()
    world.stop()
    clock.sleep_until(0.2)
    assert world.snapshot().t_s == pytest.approx(0.1)


def test_real_time_world_follows_the_clock_and_stops():
    world = World(pendulum_step, RealClock(), (0.0, 0.1, 0.0, 0.0))
    start = world.snapshot().t_s
    world.start()
    wait_until(lambda: world.snapshot().t_s > start + 0.05)
    world.stop()
    stopped_at = world.snapshot().t_s
    time.sleep(0.02)
    assert world.snapshot().t_s == stopped_at
    assert world.error is None


def test_a_real_time_world_is_stepped_when_read_and_tells_its_observer():
    clock = SettableClock()
    world = World(pendulum_step, clock, (0.0, 0.1, 0.0, 0.0))
    seen = []
    world.observe(seen.append)
    world.start()
    try:
        clock.t_s += 0.02  # long before the backstop's timed call
        snap = world.snapshot()
        assert snap.t_s == pytest.approx(clock.t_s)
        assert seen == [snap]
        assert world.snapshot() is snap and seen == [snap]  # no step, nothing new to tell
    finally:
        world.stop()


def test_real_time_world_catches_up_then_skips_when_far_behind():
    assert MAX_LAG_S < 2.0
    clock = SettableClock()
    world = World(pendulum_step, clock, (0.0, 0.1, 0.0, 0.0))
    world.start()
    try:
        clock.t_s += 0.3  # late, but within bounds: integrate every step
        wait_until(lambda: world.snapshot().t_s >= clock.t_s - 0.001)
        assert world.skips == 0
        clock.t_s += 2.0  # far behind: jump
        wait_until(lambda: world.snapshot().t_s >= clock.t_s - 0.001)
        assert world.skips == 1
        assert world.skipped_s == pytest.approx(2.0, abs=0.002)
    finally:
        world.stop()


def test_real_time_world_records_a_failing_stepper():
    def broken(state, tau_Nm, tau_push_Nm, dt_s):
        raise FloatingPointError("diverged")

    clock = SettableClock()
    world = World(broken, clock, (0.0, 0.0, 0.0, 0.0))
    world.start()
    clock.t_s += 0.01
    wait_until(lambda: world.error is not None)
    world.stop()
    assert isinstance(world.error, FloatingPointError)


def test_a_held_world_keeps_its_state_until_released():
    clock = SimClock()
    world = World(pendulum_step, clock, (0.0, 0.2, 0.0, 0.0))
    motor = ConstantTorque(0.5)
    world.add_actuator(motor)
    released = False
    world.hold_until(lambda: released)
    world.advance_to(0.1)
    snap = world.snapshot()
    assert world.held
    assert (snap.t_s, snap.theta_rad, snap.theta_dot_rad_s) == (pytest.approx(0.1), 0.2, 0.0)
    assert snap.tau_Nm == 0.5 and len(motor.calls) == 100  # the drives run while held
    released = True
    world.advance_to(0.2)
    assert not world.held
    assert world.snapshot().theta_rad != 0.2
