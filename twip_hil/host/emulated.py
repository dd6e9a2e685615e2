"""The emulated robot, assembled: the fakes on pty pairs, handed the paper's model.

This is the one place that imports ``fakes``: it gives the emulated IMU and drives the
plant's dynamics (``rk4_step`` with the run's parameters) and the clock, for ``run`` without
ports and for ``emulate``.
"""

from __future__ import annotations

import functools
import math
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from fakes import faults as fault_grammar
from fakes.robot import EmulatedRobot
from twip_hil.clock import Clock, RealClock
from twip_hil.control.model import TwipParams, rk4_step
from twip_hil.host.realtime import cut_timer_slack
from twip_hil.record.messages import truth_message

THETA0_LIMIT_DEG = 100.0  # beyond it the pendulum lies on the ground


@dataclass(frozen=True)
class EmulatedOptions:
    """How to build the emulated robot: start inclination, one line or three, faults, seed."""

    theta0_deg: float = 0.0
    gateway: bool = False
    faults: tuple[str, ...] = field(default=())
    seed: int = 0

    def to_metadata(self) -> dict[str, object]:
        return {
            "theta0_deg": self.theta0_deg,
            "gateway": self.gateway,
            "faults": list(self.faults),
            "seed": self.seed,
        }


def build(
    options: EmulatedOptions,
    params: TwipParams,
    clock: Clock,
    *,
    baud_imu: int,
    baud_drives: int,
) -> EmulatedRobot:
    """The emulated robot on ``clock``, held at theta0 until a drive is first enabled.

    ValueError for a bad option (theta0 out of range, a fault spec that does not parse).
    """
    if not (math.isfinite(options.theta0_deg) and abs(options.theta0_deg) <= THETA0_LIMIT_DEG):
        raise ValueError(
            f"bad --theta0 {options.theta0_deg}: within +-{THETA0_LIMIT_DEG:g} degrees"
        )
    specs: Iterable[fault_grammar.FaultSpec] = fault_grammar.parse_faults(options.faults).values()
    return EmulatedRobot(
        functools.partial(rk4_step, params),
        clock,
        theta0_rad=math.radians(options.theta0_deg),
        baud_imu=baud_imu,
        baud_drives=baud_drives,
        gateway=options.gateway,
        faults=specs,
        seed=options.seed,
        hold=True,
    )


def truth_source(robot: EmulatedRobot) -> Callable[[], dict[str, float]]:
    """A /plant/truth message of the emulated plant's state, now."""

    def truth() -> dict[str, float]:
        s = robot.world.snapshot()
        return truth_message(
            phi_rad=s.phi_rad,
            theta_rad=s.theta_rad,
            phi_dot_rad_s=s.phi_dot_rad_s,
            theta_dot_rad_s=s.theta_dot_rad_s,
            tau_Nm=s.tau_Nm,
            tau_push_Nm=s.tau_push_Nm,
        )

    return truth


def serve_promptly() -> None:
    """The emulated devices are threads of this process and pace bytes in ~0.1 ms steps:
    hand them the interpreter within 0.5 ms (not the default 5 ms), and on Linux cut the
    timer slack of this and every thread started after it from 50 us to 1 us, or each
    paced byte and handshake turn overshoots by that much (about 10 % of a transaction)."""
    sys.setswitchinterval(0.0005)
    cut_timer_slack()


def serve(
    options: EmulatedOptions,
    *,
    baud_imu: int,
    baud_drives: int,
    duration_s: float | None,
    stop: threading.Event,
    on_ready: Callable[[dict[str, str]], None],
) -> BaseException | None:
    """``twip-hil emulate``: serve the robot in real time until ``stop`` is set or
    ``duration_s`` has passed; ``on_ready`` gets the ports once they exist. Returns what
    stopped a device or the plant, if anything did.

    ValueError for bad options, OSError if the ports cannot be made.
    """
    robot = build(options, TwipParams(), RealClock(), baud_imu=baud_imu, baud_drives=baud_drives)
    serve_promptly()
    with robot:
        on_ready(robot.ports)
        end_s = math.inf if duration_s is None else time.monotonic() + duration_s
        while robot.error is None and not stop.wait(min(0.2, end_s - time.monotonic())):
            if time.monotonic() >= end_s:
                break
    return robot.error
