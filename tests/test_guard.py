"""The guard around a user's controller: raise, NaN, junk and a hang, as the loop sees them."""

import math
import threading
import time

import pytest

from twip_hil.control.guard import ControllerFault, GuardedController
from twip_hil.host.watchdog import ControllerHung, Watchdog


class Law:
    name = "law"

    def __init__(self, evaluate):
        self.evaluate = evaluate


def test_a_good_controller_passes_through():
    guard = GuardedController(Law(lambda *a: (1.5, {"k": 2.0})))
    assert guard.evaluate(0.1, 0.0, 0.0, 0.0) == (1.5, {"k": 2.0})


@pytest.mark.parametrize(
    ("result", "says"),
    [
        ((math.nan, {}), "returned a torque of nan"),
        ((math.inf, {}), "returned a torque of inf"),
        (("fast", {}), "returned ('fast', {}), not (torque, terms)"),
        (None, "returned None, not (torque, terms)"),
    ],
)
def test_no_finite_torque_is_a_fault(result, says):
    guard = GuardedController(Law(lambda *a: result))
    with pytest.raises(ControllerFault, match="controller law") as caught:
        guard.evaluate(0.1, 0.0, 0.0, 0.0)
    assert says in str(caught.value)


def test_an_exception_is_a_fault_with_its_traceback_kept():
    def evaluate(*args):
        raise ZeroDivisionError("gain / 0")

    with pytest.raises(ControllerFault) as caught:
        GuardedController(Law(evaluate)).evaluate(0.1, 0.0, 0.0, 0.0)
    assert str(caught.value) == "controller law raised ZeroDivisionError: gain / 0"
    assert "Traceback" in caught.value.details and "in evaluate" in caught.value.details


def test_reset_is_called_when_there_is_one():
    calls = []
    law = Law(lambda *a: (0.0, {}))
    law.reset = lambda: calls.append("reset")
    GuardedController(law).reset()
    GuardedController(Law(lambda *a: (0.0, {}))).reset()  # none: nothing to call
    assert calls == ["reset"]


def test_a_hung_call_is_stopped_from_the_watchdog_and_interrupted():
    """The hang's stop runs in the watchdog's thread while the call still sleeps; the call
    is then interrupted (time.sleep(30) does not run out)."""
    stopped_in = []
    watchdog = Watchdog(lambda: stopped_in.append(threading.current_thread().name), poll_s=0.01)
    began = time.monotonic()
    with watchdog.running(), pytest.raises(ControllerHung):
        watchdog.enter(time.monotonic() + 0.05)
        time.sleep(30)
    assert stopped_in == ["twip-watchdog"]
    assert time.monotonic() - began < 25  # interrupted, not slept out


def test_a_busy_python_loop_is_interrupted_too():
    watchdog = Watchdog(lambda: None, poll_s=0.01)
    with watchdog.running(), pytest.raises(ControllerHung):
        watchdog.enter(time.monotonic() + 0.05)
        while True:
            pass


def test_a_call_within_its_limit_is_left_alone():
    hangs = []
    watchdog = Watchdog(lambda: hangs.append(1), poll_s=0.01)
    with watchdog.running():
        for _ in range(5):
            watchdog.enter(time.monotonic() + 60.0)
            time.sleep(0.02)
            watchdog.leave()
    assert hangs == [] and not watchdog.hung


def test_a_controller_that_catches_everything_cannot_swallow_the_hang():
    watchdog = Watchdog(lambda: None, poll_s=0.01)

    def stubborn():
        try:
            time.sleep(30)
        except Exception:
            return 0.0

    with watchdog.running(), pytest.raises(ControllerHung):
        watchdog.enter(time.monotonic() + 0.05)
        stubborn()
