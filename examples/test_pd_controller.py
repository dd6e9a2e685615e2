"""A user's own test of their controller, against the emulated robot over pseudo-terminals.

python -m pytest examples/test_pd_controller.py
"""

from pathlib import Path

pytest_plugins = ["twip_hil.testing"]  # the fixture emulated_robot; or call run_emulated

PD = f"{Path(__file__).with_name('pd_controller.py')}:PD"


def test_the_pd_balances_from_20_degrees(emulated_robot):
    result = emulated_robot(PD, theta0_deg=20, duration_s=4)
    assert result.exit_code == 0, result.reason
    assert result.summary["settling_time_s"] is not None
    assert abs(result.summary["theta_deg"]["final"]) < 2
    assert {end["state"] for end in result.summary["drives_end"].values()} == {"disabled"}


def test_with_no_gains_the_robot_falls_and_the_run_faults(emulated_robot):
    result = emulated_robot(PD, theta0_deg=20, duration_s=4, kp=0.0, kd=0.0, kw=0.0)
    assert result.exit_code == 1 and "tilt" in result.reason
