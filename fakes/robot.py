"""The emulated robot: the plant, an IMU and two drives, each device on its own pty line,
all served by one reactor thread (``fakes.reactor``): the plant's steps, the paced bytes and
every device's answers, with nothing to hand over between threads on the way to a reply.

Separate lines by default (``imu``, ``left``, ``right``), as on the vehicle; with ``gateway``
one line (``drives``) reaches both drives by node id, the left drive being the gateway. The
drives' node ids and polarities (``Wiring``) are handed in by whoever builds the robot, as
the plant's dynamics are: the host's configuration holds them.
Faults are placed by role: ``imu`` on the IMU and its line; ``left`` and ``right`` on a drive
and its line; ``drives`` on both drives and on their line(s), beneath any ``left``/``right``
values. In gateway mode the drives have no lines of their own, so line faults must name
``drives``. Fault times count from the robot's construction.

With ``hold`` the robot is held at ``theta0_rad``, at rest, until the first current setpoint
reaches a drive whose power stage is on, as a hand lets go once the motors take over: a host
that connects late, arms, or enables its drives a while before its first cycle still starts
its control from the given inclination rather than from wherever the fall had taken it.
``ground_theta_rad`` is where the plant lies on the ground (``fakes.world``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from fakes.epos import EmulatedEposPort, EposDrive
from fakes.errors import EmulationError
from fakes.faults import FaultSpec, LineFaults, overlay
from fakes.gx1 import EmulatedGx1
from fakes.ports import Line
from fakes.reactor import Reactor
from fakes.world import GROUND_THETA_RAD, Clock, Stepper, World


@dataclass(frozen=True)
class Wiring:
    """How the two drives are wired: the node id each answers to (behind a gateway, the one
    that reaches it) and the polarity of its motor (+1: a positive current turns the wheels
    forward; the motors face each other, so one of them is usually -1)."""

    left_node: int
    right_node: int
    left_polarity: int
    right_polarity: int


class EmulatedRobot:
    """Built on construction (the ports exist), serving from ``start()`` until ``stop()``.

    As a context manager it starts on entry and stops on exit.
    """

    def __init__(
        self,
        step: Stepper,
        clock: Clock,
        *,
        wiring: Wiring,
        theta0_rad: float = 0.0,
        baud_imu: int = 38400,
        baud_drives: int = 115200,
        gateway: bool = False,
        faults: Iterable[FaultSpec] = (),
        seed: int = 0,
        imu_noise: bool = True,
        hold: bool = False,
        ground_theta_rad: float = GROUND_THETA_RAD,
    ) -> None:
        specs = faults_by_role(faults, gateway)
        if gateway and wiring.left_node == wiring.right_node:
            raise EmulationError(
                f"behind a gateway each drive needs its own node id, not both {wiring.left_node}"
            )
        self.epoch_s = clock.now()
        self.reactor = Reactor("twip-robot")
        self.world = World(
            step,
            clock,
            (0.0, float(theta0_rad), 0.0, 0.0),
            reactor=self.reactor,
            ground_theta_rad=ground_theta_rad,
        )
        self.lines: dict[str, Line] = {}
        self._started = self._stopped = False
        try:
            self._build(clock, specs, wiring, baud_imu, baud_drives, gateway, seed, imu_noise)
        except BaseException:
            self._close_lines()
            raise
        if hold:
            self.world.hold_until(self._a_drive_is_commanded)

    def _build(
        self,
        clock: Clock,
        specs: dict[str, FaultSpec],
        wiring: Wiring,
        baud_imu: int,
        baud_drives: int,
        gateway: bool,
        seed: int,
        imu_noise: bool,
    ) -> None:
        def add_line(role: str, baud: int, faults: LineFaults) -> Line:
            self.lines[role] = Line(
                baud=baud,
                clock=clock,
                pace=not clock.simulated,
                faults=faults,
                seed=seed * 16 + len(self.lines),
                epoch_s=self.epoch_s,
                reactor=self.reactor,
            )
            return self.lines[role]

        imu_line = add_line("imu", baud_imu, specs["imu"].line)
        shared = specs["drives"].line
        self.imu = EmulatedGx1(
            imu_line,
            self.world,
            clock,
            faults=specs["imu"].device,
            seed=seed * 16 + 8,
            noise=imu_noise,
            epoch_s=self.epoch_s,
        )
        self.left, self.right = (
            EposDrive(
                self.world,
                clock,
                node_id=node_id,
                polarity=polarity,
                faults=overlay(specs["drives"].device, specs[role].device),
                epoch_s=self.epoch_s,
            )
            for role, node_id, polarity in (
                ("left", wiring.left_node, wiring.left_polarity),
                ("right", wiring.right_node, wiring.right_polarity),
            )
        )
        self.world.add_actuator(self.left)
        self.world.add_actuator(self.right)
        if gateway:
            line = add_line("drives", baud_drives, shared)
            nodes = {self.left.node_id: self.left, self.right.node_id: self.right}
            self.drive_ports = [EmulatedEposPort(line, nodes, clock)]
        else:
            self.drive_ports = [
                EmulatedEposPort(
                    add_line(role, baud_drives, overlay(shared, specs[role].line)),
                    {drive.node_id: drive},
                    clock,
                )
                for role, drive in (("left", self.left), ("right", self.right))
            ]

    def _a_drive_is_commanded(self) -> bool:
        return self.left.commanded or self.right.commanded

    @property
    def ports(self) -> dict[str, str]:
        """Role -> the path a host opens: imu, left, right (or imu, drives with a gateway)."""
        return {role: line.slave_path for role, line in self.lines.items()}

    @property
    def error(self) -> BaseException | None:
        """What stopped the plant, a device or their reactor, if anything."""
        for part in (self.reactor, self.world, self.imu, *self.drive_ports):
            if part.error is not None:
                return part.error
        return None

    def start(self) -> None:
        """Serve. The IMU subscribes first: on a simulated clock it steps the plant to each of
        its cycle instants to sample it, and the world then steps on to the clock's time."""
        if self._started or self._stopped:
            return
        self._started = True
        self.imu.start()
        self.world.start()
        for port in self.drive_ports:
            port.start()
        self.reactor.start()

    def stop(self) -> None:
        """Stop the devices, then the plant, then the reactor and release the ptys; idempotent."""
        if self._stopped:
            return
        self._stopped = True
        try:
            self.imu.stop()
            for port in self.drive_ports:
                port.stop()
            self.world.stop()
        finally:
            self._close_lines()

    def __enter__(self) -> EmulatedRobot:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def _close_lines(self) -> None:
        self.reactor.stop()
        for line in self.lines.values():
            line.close()


def faults_by_role(faults: Iterable[FaultSpec], gateway: bool) -> dict[str, FaultSpec]:
    """One spec per role (later specs over earlier ones), every role present."""
    specs = {role: FaultSpec(role) for role in ("imu", "left", "right", "drives")}
    for spec in faults:
        if spec.role not in specs:
            raise EmulationError(f"unknown fault role {spec.role!r} (one of {', '.join(specs)})")
        old = specs[spec.role]
        specs[spec.role] = FaultSpec(
            spec.role, overlay(old.line, spec.line), overlay(old.device, spec.device)
        )
    if gateway:
        for role in ("left", "right"):
            if specs[role].line != LineFaults():
                raise EmulationError(
                    f"line faults for {role!r} need a line of their own; in gateway mode the "
                    "drives share one, so name it 'drives'"
                )
    return specs
