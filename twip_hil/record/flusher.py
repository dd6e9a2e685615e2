"""When the recorder hands the log's data to the OS: at least once a second of wall time and
once a second of log time, so a SIGKILL loses at most the last second; a thread does it when
nothing writes (a stalled or idle loop)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class Flusher:
    """The flush schedule of one log, from ``start_s`` on its clock; ``flush_if_idle`` is
    called on a daemon thread four times an ``interval_s`` until it returns False or
    ``stop`` is called."""

    def __init__(
        self, interval_s: float, start_s: float, flush_if_idle: Callable[[], bool]
    ) -> None:
        self.interval_s = interval_s
        self.last_wall_s = time.monotonic()
        self.last_log_s = start_s  # the log time of the last flush: the file has all before
        self._flush_if_idle = flush_if_idle
        self._stop = threading.Event()
        threading.Thread(target=self._run, name="recorder-flush", daemon=True).start()

    def due(self, t_s: float) -> bool:
        """A second of log time (``t_s``) or of wall time since the last flush."""
        return t_s - self.last_log_s >= self.interval_s or self.idle

    @property
    def idle(self) -> bool:
        """A second of wall time since the last flush."""
        return time.monotonic() - self.last_wall_s >= self.interval_s

    def flushed(self, t_s: float | None) -> None:
        """A flush at log time ``t_s`` (None: nothing was there to flush)."""
        self.last_wall_s = time.monotonic()
        if t_s is not None:
            self.last_log_s = t_s

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s / 4):
            if not self._flush_if_idle():
                return

    def stop(self) -> None:
        self._stop.set()
