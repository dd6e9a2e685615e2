"""Safe to start, leaving nothing behind: the emulated robot starts its run where it was asked,
and no process that ``run`` or ``sweep`` started outlives them, however they end (SIGKILL
included). Processes are watched from outside, through /proc; every wait is a generous poll,
never a timing assertion.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from twip_hil.record.logread import read_log

pytestmark = [
    pytest.mark.timeout(90),
    pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="watches processes in /proc"),
]

TWIP = [sys.executable, "-m", "twip_hil"]
PATIENCE_S = 20.0  # for a process to get going on a busy machine
GONE_WITHIN_S = 10.0  # for a process to end: generous, it is expected within a second
# The emulated IMU's pitch: 0.05 deg of white noise (sigma) on a 360/65536 deg quantum.
IMU_PITCH_TOLERANCE_DEG = 0.3


def alive(pid: int) -> bool:
    """Whether the process exists and has not ended (a zombie has)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rpartition(")")[2].split()[0] != "Z"


def children_of(pid: int) -> set[int]:
    """The live processes whose parent is ``pid``."""
    found = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rpartition(")")[2].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            found.add(int(entry.name))
    return found


def wait_for(condition: Callable[[], bool], seconds: float, what: str) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


def assert_all_end(pids: set[int]) -> None:
    wait_for(lambda: not any(alive(p) for p in pids), GONE_WITHIN_S, f"still running: {pids}")


def kill_leftovers(pids: set[int]) -> None:
    """Whatever a failed test leaves running: it must not spin on the machine for ever."""
    for pid in pids:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


# --- run: the emulated robot's process ends with the run -----------------------------------


def start_run(tmp_path: Path, *args: str) -> tuple[subprocess.Popen[str], set[int]]:
    """``run --theta0 20`` in real time until stopped, once its loop is running: the process
    and its children (the emulated robot's)."""
    log = tmp_path / "run.mcap"
    proc = subprocess.Popen(
        [*TWIP, "run", "--json", "--log", str(log), "--theta0", "20", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    active = Path(f"{log}.active")  # made once the robot's process has handed its ports
    wait_for(lambda: active.exists() or proc.poll() is not None, PATIENCE_S, "no log")
    assert proc.poll() is None, proc.communicate()
    children = children_of(proc.pid)
    assert children, "no emulated robot process"
    return proc, children


def test_a_sigkilled_run_takes_its_emulated_robot_with_it(tmp_path: Path):
    proc, children = start_run(tmp_path)
    try:
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=10)
        assert_all_end(children)
    finally:
        kill_leftovers(children)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_a_stop_signal_ends_the_run_as_a_fault_and_its_robot_with_it(tmp_path, signum):
    proc, children = start_run(tmp_path)
    try:
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 1, err
        assert err.strip().splitlines()[-1] == (
            f"twip-hil run: interrupted by {signal.Signals(signum).name}"
        )
        assert_all_end(children)
    finally:
        kill_leftovers(children)


EOF_ONLY_HOST = textwrap.dedent(
    """
    import time
    from twip_hil.control.model import TwipParams
    from twip_hil.host import emulated
    emulated.die_with_parent = lambda pid: None  # no parent-death signal: the pipe's EOF alone
    with emulated.RobotProcess(
        emulated.EmulatedOptions(), TwipParams(), baud_imu=38400, baud_drives=115200
    ):
        print("ready", flush=True)
        time.sleep(60)
    """
)


def test_without_the_parent_death_signal_the_robot_ends_on_the_pipe_eof():
    """The portable way alone: a host killed with SIGKILL closes its end of the pipe."""
    proc = subprocess.Popen(
        [sys.executable, "-c", EOF_ONLY_HOST], stdout=subprocess.PIPE, text=True
    )
    children: set[int] = set()
    try:
        assert proc.stdout is not None and proc.stdout.readline() == "ready\n"
        children = children_of(proc.pid)
        assert children
        proc.kill()
        proc.wait(10)
        assert_all_end(children)
    finally:
        kill_leftovers(children | {proc.pid})


ORPHAN = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    from twip_hil.host.lifeline import die_with_parent
    parent = os.getpid()
    child = os.fork()
    if child == 0:
        while os.getppid() == parent:  # until the parent is gone
            time.sleep(0.01)
        Path(sys.argv[1], "asked").touch()
        die_with_parent(parent)  # too late to be signalled: it must end here
        Path(sys.argv[1], "survived").touch()
        os._exit(0)
    print(child, flush=True)
    """
)


def test_a_child_whose_parent_died_before_it_asked_ends_at_once(tmp_path: Path):
    done = subprocess.run(
        [sys.executable, "-c", ORPHAN, str(tmp_path)], capture_output=True, text=True, timeout=30
    )
    assert done.returncode == 0, done.stderr
    orphan = int(done.stdout)
    try:
        assert_all_end({orphan})
        assert (tmp_path / "asked").exists()
        assert not (tmp_path / "survived").exists()
    finally:
        kill_leftovers({orphan})


# --- run: the plant starts where it was asked ----------------------------------------------


@pytest.mark.parametrize("clock", ["sim", "real"])
def test_the_first_cycle_sees_the_robot_at_its_theta0(tmp_path: Path, clock: str):
    """Held until the run's first setpoint reaches a drive, the plant has not fallen
    meanwhile (enabling the drives takes a real-time run about 0.1 s): the first /control
    theta is theta0 within the IMU's noise."""
    log = tmp_path / "start.mcap"
    done = subprocess.run(
        [*TWIP, "run", "--clock", clock, "--theta0", "20", "--duration", "0.3", "--log", str(log)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    recorded = read_log(log, topics=frozenset({"/control"}))
    (_, first), *_ = recorded.messages("/control")
    assert math.degrees(first["theta_rad"]) == pytest.approx(20.0, abs=IMU_PITCH_TOLERANCE_DEG)


# --- sweep: its pool workers end with it ---------------------------------------------------


def start_sweep(out: Path) -> tuple[subprocess.Popen[str], set[int]]:
    """A long sweep on two workers, in a session of its own (its process group is a
    terminal's), once its first batch is in ``out``: the process and its workers."""
    pytest.importorskip("pyarrow")
    proc = subprocess.Popen(
        [*TWIP, "sweep", "--axis", "theta0_deg=0:60:0.001", "--duration", "0.5",
         "--workers", "2", "--out", str(out), "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )  # fmt: skip
    wait_for(lambda: out.exists() or proc.poll() is not None, PATIENCE_S * 3, "no batch done")
    assert proc.poll() is None, proc.communicate()
    workers = children_of(proc.pid)
    assert len(workers) == 2, workers
    return proc, workers


@pytest.mark.parametrize(
    ("signum", "to_group"),
    [
        (signal.SIGHUP, False),  # hung up by another process
        (signal.SIGHUP, True),  # the terminal closed: every process of its group
        (signal.SIGINT, True),  # Ctrl-C on the terminal
    ],
    ids=["SIGHUP", "SIGHUP-to-group", "SIGINT-to-group"],
)
def test_an_interrupted_sweep_keeps_its_batches_and_ends_its_workers(tmp_path, signum, to_group):
    import pyarrow.parquet as pq

    out = tmp_path / "sweep.parquet"
    proc, workers = start_sweep(out)
    try:
        if to_group:
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 1, err
        assert err.strip().splitlines() == [
            f"twip-hil sweep: interrupted; {out} holds the finished batches (--resume continues)"
        ]
        assert pq.read_table(out).num_rows > 0
        assert_all_end(workers)
    finally:
        if proc.poll() is None:  # not reaped yet: its pid is still its own
            proc.kill()
        kill_leftovers(workers)


def test_a_sigkilled_sweep_takes_its_workers_with_it(tmp_path: Path):
    proc, workers = start_sweep(tmp_path / "sweep.parquet")
    try:
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=10)
        assert_all_end(workers)
    finally:
        if proc.poll() is None:  # not reaped yet: its pid is still its own
            proc.kill()
        kill_leftovers(workers)


FORK_SERVER_SWEEP = textwrap.dedent(
    """
    import multiprocessing
    from twip_hil.campaign import spec
    from twip_hil.campaign.sweep import run_sweep
    if __name__ == "__main__":
        multiprocessing.set_start_method("forkserver")  # Python 3.14's default on Linux
        points = spec.build(None, axes=["theta0_deg=0:60:1"], settings=[], random=None,
                            seed=None, duration_s=0.5, boundary=None)
        print(len(run_sweep(points, workers=2).rows))
    """
)


def test_workers_started_by_a_fork_server_run(tmp_path: Path):
    """Their parent is the fork server, not the sweep: that is no reason to end at once."""
    script = tmp_path / "sweep_forkserver.py"
    script.write_text(FORK_SERVER_SWEEP)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["61"]
