"""What the loop benchmark does to the machine to stand for another: busy loops at normal
priority (a user's busy desktop), and a CPU cgroup that gives a process one third of a core
(a Raspberry Pi-class host). Both are undone when their block ends.

A cgroup needs a writable (delegated) cpu hierarchy: cgroup v2 with the cpu controller
enabled for our cgroup's children, or a v1 cpu hierarchy we may create a child in, usually
as root. Where neither exists, ``cpu_cgroup`` raises ``Unavailable`` saying why, and the
benchmark prints it instead of the goal.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

PROC_CGROUP = Path("/proc/self/cgroup")
PROC_MOUNTINFO = Path("/proc/self/mountinfo")


class Unavailable(Exception):
    """No cgroup can be made here; the message says why."""


@contextlib.contextmanager
def busy_loops(count: int | None = None) -> Iterator[list[int]]:
    """``count`` (default: one per CPU) processes spinning at normal priority; their pids."""
    procs = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"])
        for _ in range(count or os.cpu_count() or 1)
    ]
    try:
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            p.kill()
            p.wait()


@dataclass(frozen=True)
class Cgroup:
    """A cgroup made for the benchmark: ``add(pid)`` moves a process (all its threads) in."""

    path: Path
    setting: str  # what confines it, as written

    def add(self, pid: int) -> None:
        (self.path / "cgroup.procs").write_text(f"{pid}\n")


def _mounts() -> list[tuple[str, str, set[str]]]:
    """(mount point, filesystem type, super options) of every cgroup mount."""
    found = []
    for line in PROC_MOUNTINFO.read_text().splitlines():
        fields, _, tail = line.partition(" - ")
        fstype, _, options = [*tail.split(), "", "", ""][:3]
        if fstype in ("cgroup", "cgroup2"):
            found.append((fields.split()[4], fstype, set(options.split(","))))
    return found


def _own_cgroups() -> dict[str, str]:
    """Our cgroup per hierarchy: controller list ("" for v2) -> path."""
    own = {}
    for line in PROC_CGROUP.read_text().splitlines():
        _, controllers, path = line.split(":", 2)
        own[controllers] = path
    return own


def _v2_parent(reasons: list[str]) -> Path | None:
    own = _own_cgroups().get("")
    for mount, fstype, _ in _mounts():
        if fstype != "cgroup2" or own is None:
            continue
        parent = Path(mount) / own.lstrip("/")
        controllers = (parent / "cgroup.controllers").read_text().split()
        if "cpu" not in controllers:
            reasons.append(f"cgroup v2 at {mount}: no cpu controller for our cgroup {own}")
            continue
        if "cpu" not in (parent / "cgroup.subtree_control").read_text().split():
            try:
                (parent / "cgroup.subtree_control").write_text("+cpu\n")
            except OSError as exc:
                reasons.append(f"cgroup v2 {parent}: cpu not delegated ({exc.strerror})")
                continue
        return parent
    return None


def _v1_parent(reasons: list[str]) -> Path | None:
    own = {c: p for cs, p in _own_cgroups().items() for c in cs.split(",")}
    for mount, fstype, options in _mounts():
        if fstype == "cgroup" and "cpu" in options and "cpu" in own:
            return Path(mount) / own["cpu"].lstrip("/")
    reasons.append("no cgroup v1 cpu hierarchy mounted")
    return None


def _make(parent: Path, name: str, settings: dict[str, str], reasons: list[str]) -> Cgroup | None:
    child = parent / name
    try:
        child.mkdir()
    except OSError as exc:
        uid = os.geteuid()
        who = "" if uid == 0 else f", not root (uid {uid}) and not delegated to us"
        reasons.append(f"cannot create a cgroup in {parent}: {exc.strerror}{who}")
        return None
    try:
        for key, value in settings.items():
            (child / key).write_text(f"{value}\n")
    except OSError as exc:
        child.rmdir()
        reasons.append(f"{child}: cannot set {key}: {exc.strerror}")
        return None
    return Cgroup(child, ", ".join(f"{k} {v!r}" for k, v in settings.items()))


def _remove(group: Cgroup, parent: Path) -> None:
    """Move any process still inside back up, then remove the cgroup."""
    with contextlib.suppress(OSError):
        for pid in (group.path / "cgroup.procs").read_text().split():
            with contextlib.suppress(OSError):
                (parent / "cgroup.procs").write_text(f"{pid}\n")
        group.path.rmdir()


@contextlib.contextmanager
def cpu_cgroup(quota_us: int = 1000, period_us: int = 3000) -> Iterator[Cgroup]:
    """A cgroup whose processes get ``quota_us`` of CPU in every ``period_us``: cgroup v2's
    ``cpu.max`` where the cpu controller is ours to use, else v1's CFS quota. Unavailable
    (with every reason) where neither can be made."""
    if not sys.platform.startswith("linux"):
        raise Unavailable(f"cgroups are Linux's; this is {sys.platform}")
    reasons: list[str] = []
    name = f"twip-bench-{os.getpid()}"
    group = parent = None
    try:
        if (parent := _v2_parent(reasons)) is not None:
            group = _make(parent, name, {"cpu.max": f"{quota_us} {period_us}"}, reasons)
        if group is None and (parent := _v1_parent(reasons)) is not None:
            settings = {"cpu.cfs_period_us": str(period_us), "cpu.cfs_quota_us": str(quota_us)}
            group = _make(parent, name, settings, reasons)
    except OSError as exc:
        reasons.append(f"reading the cgroup mounts: {exc}")
    if group is None or parent is None:
        raise Unavailable("; ".join(reasons) or "no cgroup hierarchy found")
    try:
        yield group
    finally:
        _remove(group, parent)
