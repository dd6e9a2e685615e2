"""The emulated robot, assembled: the fakes on pty pairs, handed the paper's model.

This is the one place that imports ``fakes``: it gives the emulated IMU and drives the
plant's dynamics (``rk4_step`` with the run's parameters) and the clock, for ``run`` without
ports and for ``emulate``.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import astuple, dataclass, field
from typing import Any

from fakes import faults as fault_grammar
from fakes.errors import EmulationError
from fakes.robot import EmulatedRobot, Wiring, faults_by_role
from fakes.world import Snapshot
from twip_hil.clock import Clock, RealClock, SimClock
from twip_hil.control.model import GROUND_DEG, TwipParams, rk4_step
from twip_hil.errors import UsageError
from twip_hil.host.config import LEFT_NODE_ID, RIGHT_NODE_ID, DrivesConfig
from twip_hil.host.lifeline import die_with_parent
from twip_hil.host.realtime import DEVICES_FIFO_PRIORITY, cut_timer_slack, realtime_requested
from twip_hil.record.messages import truth_message

THETA0_LIMIT_DEG = GROUND_DEG  # beyond it the pendulum lies on the ground
DEFAULT_DRIVES = DrivesConfig()


@dataclass(frozen=True)
class EmulatedOptions:
    """How to build the emulated robot: start inclination, one line or three, faults, seed."""

    theta0_deg: float = 0.0
    gateway: bool = False
    faults: tuple[str, ...] = field(default=())
    seed: int = 0

    def __post_init__(self) -> None:
        """Checked where the options are made, before anything forks: a bad value is a
        ``UsageError`` here, not an error pickled back from the robot's process."""
        if not (math.isfinite(self.theta0_deg) and abs(self.theta0_deg) <= THETA0_LIMIT_DEG):
            raise UsageError(
                f"bad --theta0 {self.theta0_deg}: within +-{THETA0_LIMIT_DEG:g} degrees"
            )
        try:
            faults_by_role(fault_grammar.parse_faults(self.faults).values(), self.gateway)
        except EmulationError as exc:
            raise UsageError(str(exc)) from None

    def to_metadata(self) -> dict[str, object]:
        return {
            "theta0_deg": self.theta0_deg,
            "gateway": self.gateway,
            "faults": list(self.faults),
            "seed": self.seed,
        }


def wiring(drives: DrivesConfig) -> Wiring:
    """The emulated drives wired as ``drives`` configures the robot: their polarities and node
    ids, where a node id 0 (the drive on the port, whatever its id) keeps the convention's."""
    return Wiring(
        left_node=drives.left_node or LEFT_NODE_ID,
        right_node=drives.right_node or RIGHT_NODE_ID,
        left_polarity=drives.left_polarity,
        right_polarity=drives.right_polarity,
    )


def build(
    options: EmulatedOptions,
    params: TwipParams,
    clock: Clock,
    *,
    baud_imu: int,
    baud_drives: int,
    drives: DrivesConfig = DEFAULT_DRIVES,
) -> EmulatedRobot:
    """The emulated robot on ``clock``, its drives wired as ``drives`` says, held at theta0
    until a drive first takes a current setpoint with its power stage on (the run's first
    cycle). On a simulated clock, the reactor serving its devices tells the clock when they
    are quiet.

    The options were checked when they were made (``EmulatedOptions``); what the devices
    still refuse (one node id for both drives behind a gateway, a bad baud) is a
    ``UsageError``, as it is the user's request.
    """
    specs: Iterable[fault_grammar.FaultSpec] = fault_grammar.parse_faults(options.faults).values()
    try:
        robot = EmulatedRobot(
            functools.partial(rk4_step, params),
            clock,
            wiring=wiring(drives),
            theta0_rad=math.radians(options.theta0_deg),
            baud_imu=baud_imu,
            baud_drives=baud_drives,
            gateway=options.gateway,
            faults=specs,
            seed=options.seed,
            hold=True,
            ground_theta_rad=math.radians(GROUND_DEG),
        )
    except EmulationError as exc:
        raise UsageError(str(exc)) from None
    if isinstance(clock, SimClock):
        clock.add_quiet_probe(robot.reactor.quiet)
    return robot


def truth_source(robot: EmulatedRobot) -> Callable[[], dict[str, float]]:
    """A /plant/truth message of the emulated plant's state, now."""
    return lambda: _truth(robot.world.snapshot())


def _truth(s: Snapshot) -> dict[str, float]:
    return truth_message(
        phi_rad=s.phi_rad,
        theta_rad=s.theta_rad,
        phi_dot_rad_s=s.phi_dot_rad_s,
        theta_dot_rad_s=s.theta_dot_rad_s,
        tau_Nm=s.tau_Nm,
        tau_push_Nm=s.tau_push_Nm,
    )


class RobotProcess:
    """The emulated robot on the real clock, served by a process of its own.

    In the host's process the devices' thread would share its interpreter, and every paced
    byte and handshake turn would wait for the loop (or the loop for them). The child builds
    the robot, hands back its ports, and answers each ``truth()`` with the plant's state over
    a pipe; it ignores the terminal's signals (the host must still be able to disable the
    drives through it) and ends when asked or when the host is gone, even killed with
    SIGKILL: the kernel's parent-death signal on Linux, and everywhere the EOF on the pipe.
    Start it from a thread that lives as long as it (``lifeline.die_with_parent``).
    """

    START_TIMEOUT_S = 10.0

    def __init__(
        self,
        options: EmulatedOptions,
        params: TwipParams,
        *,
        baud_imu: int,
        baud_drives: int,
        drives: DrivesConfig = DEFAULT_DRIVES,
        realtime: bool = False,
    ) -> None:
        context = multiprocessing.get_context("fork")  # the ptys and the pipe, nothing else
        self._conn, child = context.Pipe()
        self._process = context.Process(
            target=_serve_child,
            args=(
                options,
                params,
                baud_imu,
                baud_drives,
                drives,
                realtime,
                child,
                self._conn,
                os.getpid(),
            ),
            name="twip-hil-emulated-robot",
            daemon=True,
        )
        self._process.start()
        child.close()
        reply: object = OSError("the emulated robot's process did not start")
        if self._conn.poll(self.START_TIMEOUT_S):
            with contextlib.suppress(EOFError):
                reply = self._conn.recv()
        if isinstance(reply, BaseException):
            self.stop()
            raise reply
        self.ports: dict[str, str]
        self.refused: list[str]  # the real-time requests the system refused the devices
        self.ports, self.refused = reply  # type: ignore[misc]

    def truth(self) -> dict[str, float]:
        """A /plant/truth message of the emulated plant's state, now."""
        self._conn.send_bytes(b"t")
        return _truth(Snapshot(*self._conn.recv()))

    def stop(self) -> None:
        with contextlib.suppress(OSError, EOFError):
            self._conn.send_bytes(b"")
        self._process.join(2.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(2.0)
        self._conn.close()

    def __enter__(self) -> RobotProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _serve_child(
    options: EmulatedOptions,
    params: TwipParams,
    baud_imu: int,
    baud_drives: int,
    drives: DrivesConfig,
    realtime: bool,
    conn: Any,
    host_end: Any,
    host_pid: int,
) -> None:
    die_with_parent(host_pid)
    host_end.close()  # the host's end, forked along: held here, the host's death is no EOF
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, signal.SIG_IGN)
    try:
        robot = build(
            options, params, RealClock(), baud_imu=baud_imu, baud_drives=baud_drives, drives=drives
        )
    except (ValueError, OSError) as exc:
        conn.send(exc)
        return
    serve_promptly()
    with devices_realtime(realtime) as refused, robot:
        gc.freeze()  # the heap forked from the host too: a full collection would walk it all
        with contextlib.suppress(EOFError, OSError):  # the host is gone
            conn.send((robot.ports, refused))
            while conn.recv_bytes():  # empty: the host asks to stop
                conn.send(astuple(robot.world.snapshot()))


def serve_promptly() -> None:
    """The emulated devices are served by one thread of this process (``fakes.reactor``)
    that paces bytes in ~0.1 ms steps: hand it the interpreter within 0.5 ms (not the
    default 5 ms) when another thread holds it (the loop on a simulated clock, the truth
    requests), and on Linux cut the timer slack of this and every thread started after it
    from 50 us to 1 us, or each paced byte and handshake turn overshoots by that much
    (about 10 % of a transaction)."""
    sys.setswitchinterval(0.0005)
    cut_timer_slack()


@contextlib.contextmanager
def devices_realtime(requested: bool) -> Iterator[list[str]]:
    """With ``requested``: the devices' thread, started inside the block, at SCHED_FIFO just
    below the loop's priority, with memory locked (not pinned: the loop takes the last
    CPU). A real device answers whatever the host machine is doing; at normal priority
    every busy process on the machine delays the emulated one's turns. Yields the
    requests the system refused (none if not requested)."""
    if not requested:
        yield []
        return
    with realtime_requested(DEVICES_FIFO_PRIORITY, pin=False) as refused:
        yield refused


def serve(
    options: EmulatedOptions,
    *,
    baud_imu: int,
    baud_drives: int,
    duration_s: float | None,
    stop: threading.Event,
    on_ready: Callable[[dict[str, str]], None],
    realtime: bool = False,
    on_refused: Callable[[list[str]], None] = lambda refused: None,
) -> BaseException | None:
    """``twip-hil emulate``: serve the robot in real time until ``stop`` is set or
    ``duration_s`` has passed; ``on_ready`` gets the ports once they exist, ``on_refused``
    the real-time requests (``realtime``) the system refused, if any. Returns what stopped
    a device or the plant, if anything did.

    ValueError for bad options, OSError if the ports cannot be made.
    """
    robot = build(options, TwipParams(), RealClock(), baud_imu=baud_imu, baud_drives=baud_drives)
    serve_promptly()
    with devices_realtime(realtime) as refused, robot:
        gc.freeze()  # a full collection walks only what is made from now on: no 10 ms pause
        if refused:
            on_refused(refused)
        on_ready(robot.ports)
        end_s = math.inf if duration_s is None else time.monotonic() + duration_s
        while robot.error is None and not stop.wait(min(0.2, end_s - time.monotonic())):
            if time.monotonic() >= end_s:
                break
    return robot.error
