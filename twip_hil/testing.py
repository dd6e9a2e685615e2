"""Test a controller of one's own against the emulated robot, from pytest.

``run_emulated`` runs a controller SPEC as ``twip-hil run`` would, through the real drivers
and the devices' wire protocols over pseudo-terminals, on the simulated clock (deterministic
and faster than real time), and returns the run summary with the log::

    from twip_hil.testing import run_emulated

    def test_my_pd_balances():
        result = run_emulated("my_lab/pd.py:PD", theta0_deg=20, duration_s=5, kp=60.0)
        assert result.exit_code == 0, result.reason
        assert abs(result.summary["theta_deg"]["final"]) < 2

With ``pytest_plugins = ["twip_hil.testing"]`` in a ``conftest.py``, the fixture
``emulated_robot`` is the same function, logging into the test's temporary directory.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from twip_hil.host import config as configuration
from twip_hil.host.emulated import EmulatedOptions
from twip_hil.host.run import run
from twip_hil.record.logread import read_log
from twip_hil.record.summary import summary_of


@dataclass(frozen=True)
class RunOutcome:
    """A finished run: its summary (as ``run --json`` prints it), log and fault reason."""

    summary: dict[str, Any]
    log_path: Path
    reason: str | None  # None: the run completed

    @property
    def exit_code(self) -> int:
        """What ``twip-hil run`` would have exited with: 0 completed, 1 a fault."""
        return 0 if self.reason is None else 1


def run_emulated(
    controller: str,
    *,
    theta0_deg: float = 20.0,
    duration_s: float = 5.0,
    rate_hz: float = 100.0,
    log_path: Path | str | None = None,
    faults: tuple[str, ...] = (),
    seed: int = 0,
    config: Path | str | None = None,
    **options: Any,
) -> RunOutcome:
    """Run ``controller`` (a SPEC, with ``options``) against the emulated robot released at
    ``theta0_deg``, on the simulated clock; ``faults`` as for ``run --fault``. ``config`` is a
    TOML file as for ``run --config`` (the arguments here take precedence). A controller that
    does not load raises ``ControllerSpecError``, a bad setting ``ConfigError``."""
    overrides: dict[str, dict[str, Any]] = {
        "loop": {"controller": controller, "rate_hz": rate_hz, "duration_s": duration_s},
        "imu": {"mode": "poll"},  # the simulated clock polls the IMU
        "drives": {},
        "controller": options,
    }
    cfg = configuration.load(None if config is None else Path(config), overrides)
    result = run(
        cfg,
        None if log_path is None else Path(log_path),
        command_line=f"twip_hil.testing.run_emulated({controller!r})",
        clock="sim",
        emulated_robot=EmulatedOptions(theta0_deg, faults=tuple(faults), seed=seed),
    )
    return RunOutcome(summary_of(read_log(result.log_path)), result.log_path, result.reason)


@pytest.fixture
def emulated_robot(tmp_path: Path) -> Callable[..., RunOutcome]:
    """``run_emulated``, each run logged into the test's temporary directory."""
    runs = iter(range(1_000_000))

    def runner(controller: str, **kwargs: Any) -> RunOutcome:
        kwargs.setdefault("log_path", tmp_path / f"run-{next(runs)}.mcap")
        return run_emulated(controller, **kwargs)

    return runner


__all__ = ["RunOutcome", "emulated_robot", "run_emulated"]
