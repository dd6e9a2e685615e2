"""A child process that must not outlive its parent (the emulated robot's process, the
sweep's pool workers).

A parent killed with SIGKILL runs no cleanup: its children are reparented and go on serving
or computing for nobody, and a child that ignores the stop signals (as the emulated robot
does) cannot even be told to stop. ``die_with_parent`` ties the child to its parent on Linux;
children that read a pipe from the parent also end on its EOF, which works everywhere.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1  # prctl(2): the signal this process gets when its parent dies


def die_with_parent(parent_pid: int | None) -> None:
    """First thing in a child of ``parent_pid``: on Linux, have the kernel SIGKILL this
    process when the parent dies (strictly: when the parent's thread that started this child
    ends, so start children from a thread that lives as long as they do, such as the main
    thread). A parent that died before the request took effect has left this process
    reparented already: then it ends here at once. None: the parent is whichever process
    started this one (a fork server's child cannot tell it from a reaper, so no check).
    """
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):  # no prctl: the check below remains
            ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)
