"""The live status line of a run on a terminal."""

from __future__ import annotations

import math
import sys
import time
from typing import TextIO


class StatusLine:
    """A live line on a terminal, a few times a second: theta, tau, achieved rate, overruns;
    before the drives are armed, theta and what the run waits for."""

    def __init__(self, stream: TextIO | None = None, interval_s: float = 0.25) -> None:
        # sys.stderr as it is now, not as it was when this module was imported (a default
        # argument would keep that one, which may since have been closed or replaced).
        stream = sys.stderr if stream is None else stream
        self._stream = stream
        self._interval_s = interval_s
        self._next = 0.0
        self.enabled = stream.isatty()

    def update(self, t_s: float, theta_rad: float, tau_Nm: float, rate_hz: float, overruns: int):
        if self._due():  # called every cycle: the line is made only when it is shown
            self._show(
                f"\r t {t_s:7.2f} s  theta {math.degrees(theta_rad):+7.2f} deg  "
                f"tau {tau_Nm:+6.2f} N m  rate {rate_hz:6.1f} Hz  overruns {overruns}  "
            )

    def waiting(self, t_s: float, theta_rad: float, arm_below_deg: float) -> None:
        """The drives are off until the robot is within the arming limit (shorter than
        ``update``'s line, which overwrites it once armed)."""
        if self._due():
            self._show(
                f"\r t {t_s:7.2f} s  theta {math.degrees(theta_rad):+7.2f} deg  "
                f"waiting to arm at |theta| <= {arm_below_deg:g} deg  "
            )

    def _due(self) -> bool:
        """On a terminal, and the interval since the last line is over (it starts now)."""
        if not self.enabled:
            return False
        now = time.monotonic()
        if now < self._next:
            return False
        self._next = now + self._interval_s
        return True

    def _show(self, text: str) -> None:
        self._stream.write(text)
        self._stream.flush()

    def close(self) -> None:
        if self.enabled:
            self._stream.write("\n")
            self._stream.flush()
