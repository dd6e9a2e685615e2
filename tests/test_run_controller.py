"""A user's controller in `run`: through the real drivers against the emulated robot, with its
options, and what the drives end up doing when it raises, returns NaN or hangs."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from test_safe_stop import assert_device_side_disabled, start_emulator, stop_emulator

from twip_hil import open_log

TWIP = [sys.executable, "-m", "twip_hil"]

PD = textwrap.dedent(
    """
    import math
    import time


    class PD:
        name = "pd"

        def __init__(self, params, rate_hz, kp=60.0, kd=8.0, kw=0.5, fail_at=None, how=None):
            self.kp, self.kd, self.kw = kp, kd, kw
            self.fail_at, self.how, self.calls = fail_at, how, 0

        def reset(self):
            self.calls = 0

        def torque(self, theta, theta_dot, phi_dot, phi_dot_ref=0.0):
            self.calls += 1
            if self.calls == self.fail_at:
                if self.how == "raise":
                    raise RuntimeError("gain table empty")
                if self.how == "nan":
                    return math.nan
                if self.how == "hang":
                    time.sleep(30)
            return self.kp * theta + self.kd * theta_dot + self.kw * (phi_dot - phi_dot_ref)
    """
)


@pytest.fixture
def pd_file(tmp_path: Path) -> Path:
    path = tmp_path / "pd.py"
    path.write_text(PD)
    return path


def run(*args, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*TWIP, "run", *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


def test_a_pd_of_ones_own_balances_the_emulated_robot_and_verifies(pd_file, tmp_path):
    log = tmp_path / "pd.mcap"
    done = run("--clock", "sim", "--theta0", 20, "--duration", 3, "--controller",
               f"{pd_file}:PD", "--log", log, "--json")  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["settling_time_s"] is not None and abs(summary["theta_deg"]["final"]) < 2
    opened = open_log(log)
    assert set(opened.table("/control")["controller"]) == {"pd"}
    assert opened.run["controller"] == f"{pd_file}:PD"
    verified = subprocess.run(
        [*TWIP, "replay", str(log), "--verify"], capture_output=True, text=True
    )
    assert verified.returncode == 0, verified.stderr
    assert "torques recomputed bit for bit (pd)" in verified.stdout


def test_options_come_from_the_config_and_the_command_line_over_it(pd_file, tmp_path):
    config = tmp_path / "robot.toml"
    config.write_text(f'[loop]\ncontroller = "{pd_file}:PD"\n[controller]\nkp = 50.0\nkd = 7\n')
    log = tmp_path / "opts.mcap"
    done = run("--clock", "sim", "--theta0", 10, "--duration", 1, "--config", config,
               "--controller-opt", "kd=6.5", "--log", log)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert open_log(log).run["controller_options"] == {"kp": 50.0, "kd": 6.5}
    printed = run("--config", config, "--controller-opt", "kd=6.5", "--print-config")
    assert "[controller]\nkp = 50.0\nkd = 6.5\n" in printed.stdout


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--controller", "{dir}/none.py:PD"], "No such file"),
        (["--controller", "{dir}/pd.py:Nope"], "has no attribute 'Nope'"),
        (["--controller", "{dir}/pd.py:PD", "--controller-opt", "kq=1"], "bad options"),
        (["--controller", "{dir}/pd.py:PD", "--controller-opt", "kp"], "expected KEY=VALUE"),
        (["--controller", "nosuch"], "unknown controller 'nosuch'"),
    ],
)
def test_a_controller_that_does_not_load_is_bad_usage_before_any_log(pd_file, tmp_path, args, says):
    log = tmp_path / "never.mcap"
    done = run(*(a.format(dir=tmp_path) for a in args), "--theta0", 5, "--duration", 1,
               "--log", log)  # fmt: skip
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith("twip-hil run: ") and says in line
    assert not log.exists() and not list(tmp_path.glob("*.mcap*"))


@pytest.mark.parametrize(
    ("how", "says"),
    [
        ("raise", "controller pd raised RuntimeError: gain table empty"),
        ("nan", "controller pd returned a torque of nan"),
        ("hang", "controller pd did not return within 0.25 s of its cycle's deadline: both"),
    ],
)
def test_a_controller_that_fails_leaves_both_drives_disabled_at_zero(pd_file, tmp_path, how, says):
    """Against `emulate` in another process, on the real clock; a fresh client reads each
    drive after the run. The hang (a 30 s sleep in torque()) ends the run long before."""
    proc, ports = start_emulator()
    try:
        log = tmp_path / f"{how}.mcap"
        ports_args = [f"--port={role}={path}" for role, path in ports.items()]
        done = run(*ports_args, "--duration", 10, "--controller", f"{pd_file}:PD",
                   "--controller-opt", "fail_at=50", "--controller-opt", f'how="{how}"',
                   "--log", log, timeout=60)  # fmt: skip
        assert done.returncode == 1, done.stderr
        assert "Traceback" not in done.stderr
        assert done.stderr.strip().splitlines()[-1].startswith(f"twip-hil run: {says}")
        assert_device_side_disabled(ports, ("left", "right"))
        events = open_log(log).table("/events")["message"]
        assert any(says in m for m in events)
        if how == "raise":
            assert any("Traceback" in m and "gain table empty" in m for m in events)
        if how == "hang":  # stopped by the watchdog while the call slept, then interrupted
            assert "drives stopped" in done.stderr and "ms after that deadline" in done.stderr
    finally:
        stop_emulator(proc)
