"""The running plant: injected dynamics integrated in fixed 1 ms steps on an injected clock.

The emulated devices read the plant's true state through ``snapshot()`` and act on it as
actuators (the drives), so every device sees one consistent world. With a real clock the world
is stepped up to the clock's time when it is read (``snapshot()``) and before an actuator's
input changes (``catch_up()``, which a drive calls before it applies a write): every step
still sees the torques it would have seen stepped on time, and the world costs the devices'
thread no wake-up of its own, where a timed call at each 1 ms step was ten a control cycle.
A timed call of a ``fakes.reactor.Reactor`` (the one serving the devices, or its own) every
``BACKSTOP_S`` steps a world that nobody reads, so that a read never has more than that to
catch up. With a simulated clock it advances synchronously whenever the clock does, which
makes runs deterministic.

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
BACKSTOP_S = 0.05  # a real-time world unread this long is stepped by a timed call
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
        self._observer: Callable[[Snapshot], None] | None = None
        self._lock = threading.RLock()
        self._stepping = False  # a step's actuator or release check is running (lock held)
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

    def observe(self, observer: Callable[[Snapshot], None]) -> None:
        """Hand ``observer`` each new state a real-time world is stepped to (on the thread
        that stepped it, lock held): a process of its own can publish the plant's state
        without being asked for it."""
        with self._lock:
            self._observer = observer

    @property
    def held(self) -> bool:
        return self._release is not None

    def snapshot(self) -> Snapshot:
        """The plant now: on a real-time clock, stepped up to the clock's time first."""
        self.catch_up()
        return self._snap  # replaced whole after each step, so always consistent

    def catch_up(self, max_steps: int | None = None) -> None:
        """Real-time clock, while running: step up to the clock's time (at most
        ``max_steps``), skipping ahead if more than ``MAX_LAG_S`` behind. A stepper's failure
        stops the world and is kept in ``error``. Nothing on a simulated clock (its advance
        steps the world) or when asked from within a step."""
        if self._clock.simulated or not self._running:
            return
        with self._lock:
            if self._stepping or not self._running:
                return
            before = self._snap
            try:
                now = self._clock.now()
                if now - before.t_s > MAX_LAG_S:
                    self.skips += 1
                    self.skipped_s += self._skip_to(now - self._step_s)
                if max_steps is not None:
                    now = min(now, self._snap.t_s + max_steps * self._step_s)
                self.advance_to(now)
            except Exception as exc:  # a stepper failure ends the plant; the owner reads .error
                self.error = exc
                self._running = False
            if self._observer is not None and self._snap is not before:
                self._observer(self._snap)

    def advance_to(self, t_s: float) -> None:
        """Integrate whole steps until the next one would pass ``t_s``."""
        with self._lock:
            target = int((t_s - self._t0_s) / self._step_s + 1e-9)
            step, dt, t0 = self._step, self._step_s, self._t0_s
            actuators, pushes, ground = self._actuators, self._pushes, self._ground_rad
            snap = self._snap
            state = (snap.phi_rad, snap.theta_rad, snap.phi_dot_rad_s, snap.theta_dot_rad_s)
            n = self._steps
            self._stepping = True
            try:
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
            finally:
                self._stepping = False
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
        """The next timed call: at once while the world is behind by more than a step (it
        catches up ``_CATCH_UP_STEPS`` a call, the devices' turns in between), else
        ``BACKSTOP_S`` after its latest step."""
        if self._reactor is None:
            return
        behind_s = self._clock.now() - self._snap.t_s
        wait_s = 0.0 if behind_s > self._step_s else BACKSTOP_S - behind_s
        self._timer = self._reactor.call_at(time.monotonic() + wait_s, self._on_step)

    def _on_step(self) -> None:
        self.catch_up(_CATCH_UP_STEPS)
        if self._running:
            self._schedule_step()
