"""Is the robot wired as configured? Checked at set-up and over the first cycles.

USB serial adapters are numbered in the order they enumerate, which can change between boots,
so the lines given as ``imu``, ``left`` and ``right`` may hold other devices than named:

- a line that does not answer in its device's protocol is asked, briefly, in the other's
  (``probe``): an IMU line holding an EPOS is named as such, with the line holding the IMU;
- on lines of their own, each drive's node id (0x2000) is read: drives that hold exactly the
  configured ``[drives] left_node`` and ``right_node`` the other way round are refused. Ids
  that cannot tell the drives apart (both at the factory default, say) pass: then
- in the first cycles, the robot's response to torque is checked (``ResponseCheck``).
  Swapped drive lines (or gateway node ids) send the left command to the mirrored right motor
  and vice versa: the wheels get -tau, and the velocities read back are swapped too, so the
  torque -> phi_dot path looks normal while theta_dot answers the torque reversed. Measured
  against each other, the wheels' and the pendulum's accelerations go the reversed way round
  of eqs. 1-2. The run is refused once the evidence clearly favours that, before the robot
  falls.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from protocols import epos
from twip_hil.control.model import TwipParams, accelerations
from twip_hil.host import probe
from twip_hil.host.config import RunConfig
from twip_hil.host.drivers import DeviceFault, DeviceRefused, EposDrive, Exchange, NoAnswer

PROBE_HINT = "(twip-hil probe lists what each port holds)"

NOISE_FLOOR_RAD_S = 0.02  # the least spread of a cycle's phi_dot change about the model
DECISIVE_LOG_ODDS = 30.0  # e^30 : 1 for one sign over the other decides
MIN_INTERVALS = 3


def path_of(port: Any, role: str) -> str:
    """The device path of an opened port (pyserial's ``port``), or the role."""
    path = getattr(port, "port", None)
    return path if isinstance(path, str) else role


# --- set-up ---------------------------------------------------------------------------------


def check_node_ids(exchange: Exchange, left: EposDrive, right: EposDrive, config: RunConfig) -> str:
    """Read each drive's node id on its own line; DeviceFault if they are the configured ids
    swapped. Returns what was found, for the log. Behind a gateway the ids are what address
    the drives, and tell nothing about the wiring."""
    d = config.drives
    if left.line is right.line:
        return f"drives: behind a gateway, left node {d.left_node}, right node {d.right_node}"
    ids = []
    for drive in (left, right):
        try:
            response = exchange.call(drive.line, epos.NODE_ID.read(0), drive.timeout_s)
        except DeviceRefused:
            return f"{drive.role}: the drive does not tell its node id; not checked"
        ids.append(epos.NODE_ID.decode(response.data))  # type: ignore[union-attr]
    where = [f"{dr.role}: {path_of(dr.line.port, dr.role)}" for dr in (left, right)]
    if d.left_node != d.right_node and (ids[0], ids[1]) == (d.right_node, d.left_node):
        raise DeviceFault(
            f"{where[0]} holds drive node {ids[0]} and {where[1]} node {ids[1]}, the reverse of "
            f"[drives] left_node = {d.left_node}, right_node = {d.right_node}: are the left "
            f"and right lines swapped? {PROBE_HINT}"
        )
    found = f"drives: left line node {ids[0]}, right line node {ids[1]}"
    if ids[0] == ids[1]:
        return f"{found}: the same id, the first cycles' torque response checks the wiring"
    return found


@contextlib.contextmanager
def other_device_named(robot: Any, config: RunConfig) -> Iterator[None]:
    """A device that does not answer (``NoAnswer``) is asked in the other device's protocol:
    if it answers there, the fault names what the line holds instead."""
    try:
        yield
    except NoAnswer as exc:
        found = _what_answers(robot, config, exc.role)
        if found is None:
            raise
        raise DeviceFault(found) from None


def _what_answers(robot: Any, config: RunConfig, role: str) -> str | None:
    imu_baud, drives_baud = config.imu.baud, config.drives.baud
    lines = {line.role: line for line in robot.exchange.lines}
    if role == "imu":
        port = robot.imu.port
        if probe.answers_as(port, probe.EPOS, drives_baud) is None:
            return None
        partner = next(
            (r for r, ln in lines.items() if probe.answers_as(ln.port, probe.GX1, imu_baud)),
            None,
        )
        swap = f"are the imu and {partner} lines swapped?" if partner else "a drive line?"
        return (
            f"imu: {path_of(port, role)} answers as an EPOS drive, not a 3DM-GX1: {swap} "
            f"{PROBE_HINT}"
        )
    line = lines.get(role)
    if line is None or line.lost is not None:
        return None
    if probe.answers_as(line.port, probe.GX1, imu_baud) is None:
        return None
    return (
        f"{role}: {path_of(line.port, role)} answers as a 3DM-GX1, not an EPOS drive: are the "
        f"imu and {role} lines swapped? {PROBE_HINT}"
    )


# --- the first cycles -----------------------------------------------------------------------


class ResponseCheck:
    """Which sign the robot's response to torque has: the model's, or the reversed one.

    Any torque on the axle, the motors' or a push's, accelerates the wheels and the pendulum
    in the ratio eqs. 1-2 fix, opposite ways. With the drive lines (or the gateway's node
    ids) swapped, the wheels turn the other way than they read, so the measured wheel
    acceleration goes with the pendulum's the reversed way. For each interval between two
    readings (a new IMU sample and new wheel velocities), the torque impulse that explains
    the pendulum's change of theta_dot (beside gravity and the coupling) gives the wheels'
    change of phi_dot; it is compared with the one read, with the wheels read as they are
    (the model's sign) and negated (reversed). The evidence is the two squared misfits'
    difference over the noise (its floor, or the better fit's own spread if larger), a
    log-likelihood ratio. The torque sent is not needed: a push the controller opposes,
    which makes the pendulum move less than the torque sent predicts, does not mislead it.
    Once either side is decisive the check has done its job and stops.
    """

    def __init__(self, params: TwipParams) -> None:
        self._params = params
        self._misfit = {1: 0.0, -1: 0.0}
        self._last: tuple[float, float, float, float] | None = None  # t, theta, dtheta, dphi
        self.intervals = 0
        self.decided: int | None = None  # +1: the model's sign; -1: reversed

    def observe(self, t_s: float, theta: float, theta_dot: float, phi_dot: float) -> str | None:
        """Take this cycle's readings; the fault reason once the reversed sign is decisive,
        else None."""
        if self.decided is None:
            last = self._last
            if last is None:
                self._last = (t_s, theta, theta_dot, phi_dot)
            elif theta_dot != last[2] and phi_dot != last[3]:  # both read anew
                self._fit(last, (t_s, theta, theta_dot, phi_dot))
                self._last = (t_s, theta, theta_dot, phi_dot)
        return self._reason() if self.decided == -1 else None

    def _fit(self, a: tuple[float, ...], b: tuple[float, ...]) -> None:
        p = self._params
        dt = b[0] - a[0]
        if dt <= 0.0:
            return
        theta, theta_dot, phi_dot = ((x + y) / 2 for x, y in zip(a[1:], b[1:], strict=True))
        d_theta_dot, d_phi_dot = b[2] - a[2], b[3] - a[3]
        for sign in (1, -1):
            true_phi_dot = sign * phi_dot
            free = accelerations(p, theta, theta_dot, true_phi_dot, 0.0, 0.0)
            forced = accelerations(p, theta, theta_dot, true_phi_dot, 1.0, 0.0)
            wheel_per_Ns, pendulum_per_Ns = forced[0] - free[0], forced[1] - free[1]
            impulse_Ns = (d_theta_dot - dt * free[1]) / pendulum_per_Ns
            predicted = sign * (dt * free[0] + wheel_per_Ns * impulse_Ns)
            self._misfit[sign] += (d_phi_dot - predicted) ** 2
        self.intervals += 1
        log_odds = self.log_odds()
        if self.intervals >= MIN_INTERVALS and abs(log_odds) >= DECISIVE_LOG_ODDS:
            self.decided = -1 if log_odds > 0 else 1

    def log_odds(self) -> float:
        """ln(likelihood reversed / likelihood as modelled) of the intervals so far."""
        model, reversed_ = self._misfit[1], self._misfit[-1]
        spread = max(NOISE_FLOOR_RAD_S**2, min(model, reversed_) / max(self.intervals, 1))
        return (model - reversed_) / (2.0 * spread)

    def _reason(self) -> str:
        return (
            f"wiring: the wheels and the pendulum answer torque the reversed way round (odds "
            f"e^{self.log_odds():.0f} : 1 over {self.intervals} cycles): are the left and right "
            f"drives swapped (their lines, or behind a gateway [drives] left_node and "
            f"right_node), or [imu] sign wrong? {PROBE_HINT}"
        )
