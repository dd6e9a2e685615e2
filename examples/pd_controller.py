"""A PD controller of one's own for twip-hil: the smallest thing that balances the robot.

    twip-hil sim --theta0 20 --controller examples/pd_controller.py:PD
    twip-hil run --theta0 20 --duration 10 --controller examples/pd_controller.py:PD
    twip-hil run --port imu=/dev/ttyUSB0 --port left=/dev/ttyUSB1 --port right=/dev/ttyUSB2 \\
        --controller examples/pd_controller.py:PD --controller-opt kp=55
    twip-hil replay logs/run-....mcap --verify

twip-hil calls ``PD(params, rate_hz, **options)`` once, ``reset()`` before the first cycle,
and ``torque(...)`` every cycle. The torque is both motors' together in N m, unsaturated:
the host clips it to the motors' limit. theta > 0 leans forward, and a positive torque drives
the wheels forward, under the pendulum.
"""

from twip_hil import TwipParams


class PD:
    """tau = kp theta + kd theta_dot + kw (phi_dot - phi_dot_ref)."""

    name = "pd"

    def __init__(
        self, params: TwipParams, rate_hz: float, kp: float = 60.0, kd: float = 8.0, kw: float = 0.5
    ) -> None:
        self.kp, self.kd, self.kw = kp, kd, kw

    def reset(self) -> None:
        """Nothing to forget: the law has no state."""

    def torque(
        self, theta: float, theta_dot: float, phi_dot: float, phi_dot_ref: float = 0.0
    ) -> float:
        return self.kp * theta + self.kd * theta_dot + self.kw * (phi_dot - phi_dot_ref)
