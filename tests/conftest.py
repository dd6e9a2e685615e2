"""Fixtures shared by the tests."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator

import pytest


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
        for path in paths:
            fds.append(os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK))

    yield hold
    for fd in fds:
        os.close(fd)
