"""Fixtures shared by the tests; the test doubles they share are in ``doubles.py``."""

from __future__ import annotations

import contextlib
import functools
import os
import subprocess
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import pytest

from twip_hil.record.logpath import active_path_for
from twip_hil.record.logread import LogError, read_log


@pytest.fixture
def hold_ptys() -> Iterator[Callable[[Iterable[str]], None]]:
    """``hold_ptys(paths)``: keep a client open on each pty slave until the test ends.

    The kernel hands a pty's number to the next pty made (by any test on any worker) as soon
    as its master and every open slave are closed. A test that uses a path after the pty's
    owner may have closed it (a line that hung up, an ``emulate`` that ended, a check that a
    closed line's path is gone) may meet, or lock, another test's pty. Held open, the number
    stays this test's: the path can only be this pty's or none. Call it right after the
    pty was made, while its owner surely holds it. The client never reads, sets nothing and
    takes no lock, so the host under test opens and locks the port as usual.
    """
    fds: list[int] = []

    def hold(paths: Iterable[str]) -> None:
        fds.extend(map(hold_pty, paths))

    yield hold
    for fd in fds:
        os.close(fd)


def hold_pty(path: str) -> int:
    """A client on the pty slave ``path`` that keeps its number taken (see ``hold_ptys``);
    close the descriptor returned when done."""
    return os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)


@pytest.fixture
def wait_for_the_loop() -> Callable[..., None]:
    """``wait_for_the_loop(log, run=None, limit_s=30)``: until the unfinished log of a run
    (``run``, the process, still alive) holds a /loop message, i.e. its loop has started; the
    recorder flushes at least once a second. Set-up on a loaded machine can take seconds:
    a test that sleeps a fixed while instead takes the machine's speed for granted."""

    def wait(log: Path, run: subprocess.Popen | None = None, limit_s: float = 30.0) -> None:
        active = active_path_for(log)
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline and (run is None or run.poll() is None):
            with contextlib.suppress(LogError, OSError):  # not created, no whole chunk yet
                if read_log(active, topics=frozenset({"/loop"})).counts.get("/loop"):
                    return
            time.sleep(0.05)
        pytest.fail(f"the run's loop did not start within {limit_s} s")

    return wait


def twip_hil_cli(*args: str | Path) -> int:
    """The exit status of ``twip-hil ARGS`` run in this process, as the console script
    would return it; what it prints goes to this process's stdout and stderr (``capsys``)."""
    code = _cli_command()([str(arg) for arg in args], prog_name="twip-hil", standalone_mode=False)
    return code if isinstance(code, int) else 0


@functools.cache
def _cli_command() -> Any:
    """The command line's click command, built once (typer builds it a call otherwise)."""
    import typer

    from twip_hil.cli import app

    return typer.main.get_command(app)
