"""The machine's floor for a handoff between processes over a pty, which a sleep loop does
not see: a sleep's wake-up is a timer on its own CPU, while every turn of the loop's I/O is a
process blocked on a pty woken by another process's write, often across CPUs. On a virtual
machine whose idle CPUs are slow to wake, that wake-up can cost a millisecond while a bare
sleep loop still holds its rate; the loop and emulator benchmarks print it beside their own
turns so that such a machine shows as such."""

from __future__ import annotations

import os
import pty
import select
import time
import tty
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def pty_echo(answer_s: float = 0.0) -> Iterator[int]:
    """A forked device that echoes every byte written to the yielded pty end ``answer_s``
    after reading it (the wire's time), in raw mode, until the block ends."""
    master, slave = pty.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    pid = os.fork()
    if pid == 0:  # the echoing device
        while (data := os.read(master, 64)) != b"q":
            if answer_s:
                time.sleep(answer_s)
            os.write(master, data)
        os._exit(0)
    try:
        yield slave
    finally:
        os.write(slave, b"q")
        os.waitpid(pid, 0)
        os.close(master)
        os.close(slave)


def round_trips_us(trips: int = 2000, gap_s: float = 0.0003) -> list[float]:
    """Sorted wall-clock times of a byte to the echo and back (two wake-ups, no pacing), one
    every ``gap_s`` so that the CPUs fall idle between trips as they do between turns."""
    times_us = []
    with pty_echo() as port:
        for _ in range(trips):
            start = time.perf_counter()
            os.write(port, b"x")
            select.select([port], [], [], 1.0)
            os.read(port, 64)
            times_us.append(1e6 * (time.perf_counter() - start))
            time.sleep(gap_s)
    return sorted(times_us)


def describe(times_us: list[float], where: str = "") -> str:
    """One line for a benchmark's header; ``where``: what the machine was doing meanwhile."""
    p50, p99 = times_us[len(times_us) // 2], times_us[int(0.99 * (len(times_us) - 1))]
    return (
        f"handoff floor{where}, a byte to another process over a pty and back (two wake-ups): "
        f"p50 {p50:.0f} us, p99 {p99:.0f} us, max {times_us[-1]:.0f} us"
    )
