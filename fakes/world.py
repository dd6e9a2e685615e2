"""The running plant: injected dynamics integrated in fixed 1 ms steps on an injected clock.

The emulated devices read the plant's true state through ``snapshot()`` and act on it as
actuators (the drives), so every device sees one consistent world. With a real clock the world
steps as timed calls of a ``fakes.reactor.Reactor`` (the one serving the devices, or its own),
one at each step's end, and catches up when late; with a simulated clock it advances
synchronously whenever the clock does, which makes runs deterministic.

A world can be held still, as a hand holds the robot at its initial inclination until the
motors are live: time runs and the actuators are called, but the state stays put until a
release condition holds (``hold_until``).

Ground contact: beyond |theta| = ``ground_theta_rad`` (default 100 degrees) the pendulum lies
on the ground. theta is held there and theta_dot is zeroed while it points further into the
ground; a motion back towards upright is free. The wheels keep turning (phi is not
constrained). Another robot's ground lies elsewhere: its IMU reads it through its own
quantization, which the ground angle lets an emulated robot reproduce.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from fakes.errors import EmulationError
from fakes.reactor import Reactor, Timer

State = tuple[float, float, float, float]  # (phi_rad, theta_rad, phi_dot_rad_s, theta_dot_rad_s)
Stepper = Callable[[State, float, float, float], State]  # (state, tau_Nm, tau_push_Nm, dt_s)

GROUND_THETA_RAD = math.radians(100.0)
MAX_LAG_S = 0.5  # a real-time world further behind than this skips ahead instead of catching up
_CATCH_UP_STEPS = 10  # steps per timed call when late: the devices' turns come in between


class Clock(Protocol):
    simulated: bool

    def now(self) -> float: ...


@dataclass(frozen=True, slots=True)
class Snapshot:
    """The plant at ``t_s`` and the torques applied over the step that led there."""

    t_s: float
    phi_rad: float
    theta_rad: float
    phi_dot_rad_s: float
    theta_dot_rad_s: float
    tau_Nm: float
    tau_push_Nm: float


class Actuator(Protocol):
    def torque_Nm(self, t_s: float, dt_s: float, snap: Snapshot) -> float:
        """Wheel torque to apply over the step [t_s, t_s + dt_s); called once per step."""
        ...


class World:
    def __init__(
        self,
        step: Stepper,
        clock: Clock,
        initial_state: State,
        *,
        step_s: float = 0.001,
        reactor: Reactor | None = None,
        ground_theta_rad: float = GROUND_THETA_RAD,
    ) -> None:
        if not step_s > 0.0:
            raise EmulationError(f"step_s must be positive, got {step_s}")
        if not 0.0 < ground_theta_rad <= math.pi:
            raise EmulationError(f"ground_theta_rad must be within (0, pi], got {ground_theta_rad}")
        self._ground_rad = float(ground_theta_rad)
        self._step = step
        self._clock = clock
        self._step_s = float(step_s)
        self._t0_s = float(clock.now())
        self._steps = 0
        phi, theta, phi_dot, theta_dot = (float(x) for x in initial_state)
        self._snap = Snapshot(self._t0_s, phi, theta, phi_dot, theta_dot, 0.0, 0.0)
        self._actuators: list[Actuator] = []
        self._pushes: list[tuple[float, float, float]] = []  # (start_s, end_s, torque_Nm)
        self._release: Callable[[], bool] | None = None  # set while held
        self._lock = threading.Lock()
        self._running = False
        self._shared_reactor = reactor
        self._reactor: Reactor | None = None  # serving the real-time steps while running
        self._timer: Timer | None = None
        self.skips = 0  # times the real-time world fell more than MAX_LAG_S behind
        self.skipped_s = 0.0
        self.error: BaseException | None = None  # what ended the real-time stepping, if anything

    @property
    def step_s(self) -> float:
        return self._step_s

    def add_actuator(self, actuator: Actuator) -> None:
        with self._lock:
            self._actuators.append(actuator)

    def schedule_push(self, start_s: float, torque_Nm: float, duration_s: float) -> None:
        """A disturbance torque on the pendulum over [start_s, start_s + duration_s) clock time."""
        with self._lock:
            self._pushes.append((float(start_s), float(start_s + duration_s), float(torque_Nm)))

    def hold_until(self, release: Callable[[], bool]) -> None:
        """Hold the state still until ``release()`` is true (checked once per step)."""
        with self._lock:
            self._release = release

    @property
    def held(self) -> bool:
        return self._release is not None

    def snapshot(self) -> Snapshot:
        return self._snap  # replaced whole after each step, so always consistent

    def advance_to(self, t_s: float) -> None:
        """Integrate whole steps until the next one would pass ``t_s``."""
        with self._lock:
            target = int((t_s - self._t0_s) / self._step_s + 1e-9)
            step, dt, t0 = self._step, self._step_s, self._t0_s
            actuators, pushes, ground = self._actuators, self._pushes, self._ground_rad
            snap = self._snap
            state = (snap.phi_rad, snap.theta_rad, snap.phi_dot_rad_s, snap.theta_dot_rad_s)
            n = self._steps
            while n < target:
                t = t0 + n * dt
                tau = 0.0
                for actuator in actuators:
                    tau += actuator.torque_Nm(t, dt, snap)
                push = 0.0
                for start_s, end_s, torque in pushes:
                    if start_s <= t < end_s:
                        push += torque
                if self._release is None or self._release():  # else held: a hand takes it all
                    self._release = None
                    phi, theta, phi_dot, theta_dot = step(state, tau, push, dt)
                    if theta > ground:
                        theta, theta_dot = ground, min(theta_dot, 0.0)
                    elif theta < -ground:
                        theta, theta_dot = -ground, max(theta_dot, 0.0)
                    state = (phi, theta, phi_dot, theta_dot)
                n += 1
                snap = Snapshot(t0 + n * dt, *state, tau, push)
                self._snap = snap
            self._steps = n

    def start(self) -> None:
        """Run: subscribe to a simulated clock, or step on the reactor (started here if the
        world's own)."""
        if self._running:
            return
        self._running = True
        if self._clock.simulated:
            self.advance_to(self._clock.now())
            self._clock.subscribe(self._on_advance)
            return
        self._skip_to(self._clock.now())  # time before start is not lateness
        self._reactor = self._shared_reactor or Reactor("twip-world")
        self._schedule_step()
        if self._shared_reactor is None:
            self._reactor.start()

    def stop(self) -> None:
        """Stop integrating; idempotent. The plant state stays readable."""
        self._running = False
        reactor, self._reactor = self._reactor, None
        if reactor is None:
            return
        if self._timer is not None:
            reactor.cancel(self._timer)  # waits for a step under way
        if reactor is not self._shared_reactor:
            reactor.stop()

    def _on_advance(self, t_s: float) -> None:
        if self._running:
            self.advance_to(t_s)

    def _skip_to(self, t_s: float) -> float:
        """Jump the world's time to ``t_s`` without integrating (the state is held)."""
        with self._lock:
            missed = int((t_s - self._t0_s) / self._step_s + 1e-9) - self._steps
            if missed <= 0:
                return 0.0
            self._steps += missed
            snap = self._snap
            self._snap = Snapshot(
                self._t0_s + self._steps * self._step_s,
                snap.phi_rad,
                snap.theta_rad,
                snap.phi_dot_rad_s,
                snap.theta_dot_rad_s,
                snap.tau_Nm,
                snap.tau_push_Nm,
            )
            return missed * self._step_s

    def _schedule_step(self) -> None:
        """The next timed call: at the end of the step under way, or at once when late."""
        if self._reactor is None:
            return
        wait_s = self._snap.t_s + self._step_s - self._clock.now()
        self._timer = self._reactor.call_at(time.monotonic() + max(0.0, wait_s), self._on_step)

    def _on_step(self) -> None:
        if not self._running:
            return
        try:
            now = self._clock.now()
            if now - self._snap.t_s > MAX_LAG_S:
                self.skips += 1
                self.skipped_s += self._skip_to(now - self._step_s)
            self.advance_to(min(now, self._snap.t_s + _CATCH_UP_STEPS * self._step_s))
        except Exception as exc:  # a stepper failure ends the plant; the owner reads .error
            self.error = exc
            self._running = False
            return
        self._schedule_step()
