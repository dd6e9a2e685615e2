"""One thread that serves a set of emulated devices: a select over their pty masters and a
heap of timed calls (the paced chunk releases, IMU frames, plant steps).

Why one thread: with a thread per line, per device and for the plant, a device woken by the
host's bytes first waited for whichever of the others held the interpreter, and every paced
chunk was a sleep and a wake-up of its own thread. Here the wake-up on the host's bytes runs
the device at once, and what it sends is released by the same thread when the wire allows.

Within one turn of the loop the readable lines are served before the timed calls that are
due, so a device's answer never waits behind a plant step.

A call the host sees the time of (a chunk released to it, ``precise=True``) is not left to
the timer alone: a sleep in select() wakes tens of microseconds late on a machine whose idle
CPUs sleep deeply (p50 56 us, p99 126 us for a 0.9 ms wait on one here), and a device turn
has one such wake-up. The loop wakes ``SPIN_S`` before such a call and polls its lines until
it is due (then p50 0.1 us, p99 28 us), at the cost of that much CPU a call.

Callbacks run with the reactor's lock held; another thread's call (registering, cancelling,
``stop``) waits for the callback running, so once it returns that callback is over and no
cancelled one will run.
"""

from __future__ import annotations

import contextlib
import errno
import heapq
import itertools
import os
import select
import threading
import time
from collections.abc import Callable

_IDLE_S = 1.0  # with nothing timed, the loop still looks around this often
SPIN_S = 0.0001  # a precise call's wake-up this much early, the rest polled


class Timer:
    """A timed call; ``cancel()`` before it runs drops it."""

    __slots__ = ("callback", "due_s", "wake_s")

    def __init__(self, callback: Callable[[], None], due_s: float, precise: bool) -> None:
        self.callback: Callable[[], None] | None = callback
        self.due_s = due_s
        self.wake_s = due_s - SPIN_S if precise else due_s  # the loop's select() ends here

    def cancel(self) -> None:
        self.callback = None


class Reactor:
    """Serves readers and timers from ``start()`` until ``stop()``; any thread may register.

    An exception from a callback ends the loop and is kept in ``error``.
    """

    def __init__(self, name: str = "twip-fakes") -> None:
        self._name = name
        self._readers: dict[int, Callable[[], None]] = {}
        self._timers: list[tuple[float, int, Timer]] = []
        self._quiet_hooks: list[Callable[[], None]] = []
        self._order = itertools.count()  # equal due times run in the order they were asked
        self._lock = threading.RLock()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._closed = False
        self.error: BaseException | None = None
        # When (time.monotonic) the loop's select() last returned: the readers it woke all
        # had their bytes by then, however long the ones served before them took.
        self.woke_s = 0.0

    def add_reader(self, fd: int, callback: Callable[[], None]) -> None:
        """Call ``callback()`` whenever ``fd`` is readable."""
        with self._lock:
            self._readers[fd] = callback
            self._wake()

    def remove_reader(self, fd: int) -> None:
        with self._lock:
            self._readers.pop(fd, None)

    def call_at(
        self, due_s: float, callback: Callable[[], None], *, precise: bool = False
    ) -> Timer:
        """Call ``callback()`` once at ``due_s`` (time.monotonic) or as soon after as it can;
        ``precise``: within microseconds of it, polling the lines for the last ``SPIN_S``."""
        timer = Timer(callback, due_s, precise)
        with self._lock:
            first = not self._timers or timer.wake_s < self._timers[0][0]
            heapq.heappush(self._timers, (timer.wake_s, next(self._order), timer))
            if first:
                self._wake()
        return timer

    def cancel(self, timer: Timer) -> None:
        """Drop ``timer``; once it returns, no callback of this reactor is running."""
        with self._lock:
            timer.cancel()

    def quiet(self) -> bool:
        """Nothing in flight: no callback running (the lock waits for it), no timed call due
        to come, no reader with bytes unread. Then the devices send nothing until bytes
        come: what a simulated clock tells a host that waits for an answer. Found quiet, the
        quiet hooks run before it answers."""
        with self._lock:
            if any(timer.callback is not None for _, _, timer in self._timers):
                return False
            fds = list(self._readers)
            try:
                if fds and select.select(fds, [], [], 0)[0]:
                    return False
            except OSError:  # a line closed under us: look again later
                return False
            for hook in list(self._quiet_hooks):
                hook()
            return True

    def add_quiet_hook(self, hook: Callable[[], None]) -> None:
        """Call ``hook()`` (lock held, as a callback) whenever ``quiet()`` finds nothing in
        flight: a device waiting for bytes that the host will not send now (the host asks
        when it waits in vain) can give up there, as its timeout would have on the wire."""
        with self._lock:
            self._quiet_hooks.append(hook)

    def remove_quiet_hook(self, hook: Callable[[], None]) -> None:
        with self._lock, contextlib.suppress(ValueError):  # never added, or removed already
            self._quiet_hooks.remove(hook)

    def start(self) -> None:
        with self._lock:
            if self._thread is not None or self._stopping:
                return
            self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """End the loop (after the callback running, if any) and release it; idempotent."""
        with self._lock:
            if self._stopping:
                return
            self._stopping = True
            self._wake()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join()
        with self._lock:
            self._closed = True
            os.close(self._wake_r)
            os.close(self._wake_w)

    def _wake(self) -> None:
        """Cut short the loop's select() (lock held): a registration from another thread."""
        if self._closed or self._thread is threading.current_thread():
            return
        with contextlib.suppress(BlockingIOError):  # full: a wake-up is pending anyway
            os.write(self._wake_w, b"\0")

    def _run(self) -> None:
        lock, timers, wake_r = self._lock, self._timers, self._wake_r
        lock.acquire()
        try:
            while not self._stopping:
                while timers and timers[0][2].callback is None:
                    heapq.heappop(timers)
                timeout_s = _IDLE_S
                if timers:  # a precise call in its last SPIN_S: 0, a poll
                    timeout_s = min(_IDLE_S, max(0.0, timers[0][2].wake_s - time.monotonic()))
                readers = self._readers
                fds = [wake_r, *readers]
                lock.release()
                try:
                    readable, _, _ = select.select(fds, [], [], timeout_s)
                    self.woke_s = time.monotonic()
                except OSError as exc:  # a line closed since the list was made: look again
                    if exc.errno != errno.EBADF:
                        raise
                    readable = []
                finally:
                    lock.acquire()
                for fd in readable:
                    if fd == wake_r:
                        while _drain(wake_r):
                            pass
                    elif (callback := readers.get(fd)) is not None:
                        callback()
                now_s = time.monotonic()
                due = []
                while timers and timers[0][0] <= now_s:
                    _, order, timer = heapq.heappop(timers)
                    if timer.due_s > now_s:  # woken early for it: polled from now on
                        heapq.heappush(timers, (timer.due_s, order, timer))
                    else:
                        due.append((timer.due_s, order, timer))
                for _, _, timer in sorted(due):  # in due order, whatever their wake-ups
                    if self._stopping:
                        break
                    if timer.callback is not None:
                        timer.callback()
        except BaseException as exc:  # a failing device ends the loop; the owner reads .error
            self.error = exc
        finally:
            lock.release()


def _drain(fd: int) -> bool:
    try:
        return bool(os.read(fd, 512))
    except BlockingIOError:
        return False
