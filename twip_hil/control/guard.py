"""A user's controller, called where its failures cannot pass for torques.

The controller is code the host does not trust: it may raise, or return NaN or something
that is no number. Either is a ``ControllerFault`` of the cycle, which ends the run (or the
simulation) the usual safe way, with the traceback kept for the log's ``/events``. A call
that never returns is the host loop's watchdog's (``twip_hil.host.watchdog``).
"""

from __future__ import annotations

import math
import traceback
from collections.abc import Callable
from typing import Any

from twip_hil.control.controller import Evaluating
from twip_hil.errors import RunFault


class ControllerFault(RunFault):
    """The controller raised or returned no finite torque; the message is the run's reason."""

    def __init__(self, reason: str, details: str | None = None) -> None:
        super().__init__(reason)
        self.details = details  # the traceback, for the log's /events


class GuardedController:
    """Calls ``controller.evaluate``, turning whatever it does wrong into a ControllerFault."""

    def __init__(self, controller: Evaluating) -> None:
        self.controller = controller
        self.name = controller.name

    def reset(self) -> None:
        """The controller's ``reset()``, if it has one (once, before the first cycle)."""
        reset = getattr(self.controller, "reset", None)
        if callable(reset):
            self._call(reset)

    def evaluate(
        self, theta: float, theta_dot: float, phi_dot: float, phi_dot_ref: float
    ) -> tuple[float, dict[str, float]]:
        result = self._call(self.controller.evaluate, theta, theta_dot, phi_dot, phi_dot_ref)
        try:
            tau, terms = result
            tau = float(tau)
        except (TypeError, ValueError):
            raise ControllerFault(
                f"controller {self.name} returned {_short(result)}, not (torque, terms)"
            ) from None
        if not math.isfinite(tau):
            raise ControllerFault(f"controller {self.name} returned a torque of {tau}")
        return tau, terms

    def _call(self, method: Callable[..., Any], *args: float) -> Any:
        try:
            return method(*args)
        except Exception as exc:
            raise ControllerFault(
                f"controller {self.name} raised {type(exc).__name__}: {_short(exc)}",
                traceback.format_exc(),
            ) from None


def _short(value: Any, limit: int = 120) -> str:
    text = " ".join(str(value).split()) or repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
