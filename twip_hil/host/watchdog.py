"""The watchdog of a user's controller inside the loop: a call that never returns.

A call that outlives its cycle's deadline by ``HANG_GRACE_S`` is hung. The ``Watchdog``
thread, which looks every ``POLL_S``, stops the drives itself while the call is still stuck,
then interrupts the main thread with ``HUNG_SIGNAL``, whose handler raises ``ControllerHung``
out of the controller's code (a ``BaseException``, so that a controller's own ``except
Exception`` cannot swallow it). A sleep or a Python loop is interrupted so; C code that holds
the interpreter lock is not, and nothing inside the process could be.

The watchdog costs a wake-up every ``POLL_S`` and a lock per call: nothing a cycle waits for.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

HANG_GRACE_S = 0.25
"""How far past its deadline a controller call may run before it counts as hung: above the
wake-up lateness of a busy machine, and with ``POLL_S`` and a drive's stop inside 0.5 s."""
POLL_S = 0.05
UNWIND_S = 2.0
"""How long the interrupted main thread has to come out of the controller before the watchdog
gives up on it (``on_stuck``): C code that ignores signals."""
HUNG_SIGNAL = signal.SIGUSR2


class ControllerHung(BaseException):
    """Raised in the main thread out of a controller call the watchdog gave up on."""


class Watchdog:
    """Watches the controller calls of the main thread from a thread of its own.

    ``on_hang`` runs in the watchdog's thread once a call has outlived its limit; it must
    stop the drives without the main thread's help (which is stuck). The main thread is then
    interrupted; ``leave`` raises ControllerHung as well, should the call return just then.
    If the watched block has not ended ``UNWIND_S`` later, ``on_stuck`` runs (it may end the
    process: the drives are stopped already).
    """

    def __init__(
        self,
        on_hang: Callable[[], None],
        on_stuck: Callable[[], None] | None = None,
        *,
        poll_s: float = POLL_S,
    ) -> None:
        self._on_hang = on_hang
        self._on_stuck = on_stuck
        self._poll_s = poll_s
        self._lock = threading.Lock()
        self._limit_s: float | None = None  # time.monotonic() by which the call must be done
        self._stopped = threading.Event()
        self.hung = False

    @contextlib.contextmanager
    def running(self) -> Iterator[Watchdog]:
        """The watchdog's thread and the main thread's handler of HUNG_SIGNAL, for a block."""
        on_main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(HUNG_SIGNAL, self._interrupted) if on_main else None
        thread = threading.Thread(target=self._watch, name="twip-watchdog", daemon=True)
        thread.start()
        try:
            yield self
        finally:
            self._stopped.set()
            thread.join()
            if on_main:
                signal.signal(HUNG_SIGNAL, previous)

    def enter(self, limit_s: float) -> None:
        """A call starts that must be over by ``limit_s`` (time.monotonic())."""
        self._limit_s = limit_s

    def leave(self) -> None:
        with self._lock:
            self._limit_s = None
            hung = self.hung
        if hung:
            raise ControllerHung

    def _watch(self) -> None:
        main = threading.main_thread().ident
        while not self._stopped.wait(self._poll_s):
            with self._lock:
                limit = self._limit_s
                if limit is None or time.monotonic() < limit or self.hung:
                    continue
                self.hung = True
            self._on_hang()
            if main is not None and signal.getsignal(HUNG_SIGNAL) == self._interrupted:
                signal.pthread_kill(main, HUNG_SIGNAL)
            if not self._stopped.wait(UNWIND_S) and self._on_stuck is not None:
                self._on_stuck()
            return

    def _interrupted(self, signum: int, frame: Any) -> None:
        if self.hung and self._limit_s is not None:
            raise ControllerHung
