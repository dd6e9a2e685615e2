"""One exception root per package: a caller catches ``TwipHilError`` (``ProtocolError``,
``EmulationError``) for anything the package refused, and the command line tells a usage
error (exit 2) from a run that failed (exit 1) by class, never by ``ValueError``."""

import importlib
import inspect
import pkgutil

import pytest
from typer.testing import CliRunner

import fakes
import protocols
import twip_hil
from fakes.errors import EmulationError
from protocols.errors import ProtocolError
from twip_hil.errors import TwipHilError
from twip_hil.host.watchdog import ControllerHung

ROOTS = {protocols: ProtocolError, fakes: EmulationError, twip_hil: TwipHilError}
# raised into a hung controller: a BaseException, past the user's own ``except Exception``
NOT_UNDER_ROOT = {ControllerHung}


def _exceptions_defined_in(package):
    for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
        if info.name.endswith(("__main__", ".cli")) or ".plot" in info.name:
            continue
        module = importlib.import_module(info.name)
        for name, value in vars(module).items():
            if (
                inspect.isclass(value)
                and issubclass(value, BaseException)
                and value.__module__ == module.__name__
                and not name.startswith("_")
            ):
                yield value


@pytest.mark.parametrize("package", list(ROOTS), ids=lambda p: p.__name__)
def test_every_public_exception_derives_from_its_package_root(package):
    found = set(_exceptions_defined_in(package))
    assert ROOTS[package] in found
    strays = {c.__qualname__ for c in found - NOT_UNDER_ROOT if not issubclass(c, ROOTS[package])}
    assert not strays


def test_a_plain_valueerror_from_inside_is_no_usage_error(monkeypatch):
    """A bug deep in a command (a bare ValueError) must not read as bad input (exit 2)."""
    from twip_hil import sim
    from twip_hil.cli import app

    def broken(*args, **kwargs):
        raise ValueError("a bug, not the user's input")

    monkeypatch.setattr(sim, "run_sim", broken)
    result = CliRunner().invoke(app, ["sim", "--duration", "0.1"])
    assert result.exit_code != 2
    assert isinstance(result.exception, ValueError)


def test_theta0_zero_on_hardware_is_refused_before_any_port_opens(tmp_path):
    """``--theta0 0`` was taken as not given (a ``!= 0.0`` test) and passed silently."""
    from twip_hil.cli import app

    ports = [f"--port={role}={tmp_path / role}" for role in ("imu", "left", "right")]
    result = CliRunner().invoke(app, ["run", *ports, "--theta0", "0", "--log", ""])
    assert result.exit_code == 2
    assert "--theta0: only for the emulated robot" in result.output


@pytest.mark.parametrize(
    ("option", "words"),
    [(["--theta0", "120"], "bad --theta0 120"), (["--fault", "left:nonsense=1"], "unknown key")],
)
def test_bad_emulated_options_are_refused_before_the_robot_forks(monkeypatch, option, words):
    from twip_hil.cli import app
    from twip_hil.host import emulated

    def no_fork(*args, **kwargs):
        raise AssertionError("the emulated robot was started")

    monkeypatch.setattr(emulated.RobotProcess, "__init__", no_fork)
    result = CliRunner().invoke(app, ["run", *option, "--duration", "1", "--log", ""])
    assert result.exit_code == 2
    assert words in result.output
