"""Real-time hygiene of the loop, measured where the loop records it: no garbage collection
inside a cycle, the interpreter's collector back as it was after the run, and the opt-in
``[loop] realtime`` requests either granted or refused in one warning line, and undone."""

from __future__ import annotations

import gc
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from twip_hil.host import config as configuration
from twip_hil.host import run as running
from twip_hil.host.emulated import EmulatedOptions
from twip_hil.host.realtime import SlackCollector, realtime_requested
from twip_hil.record.logread import read_log


def test_no_collection_inside_a_cycle_and_the_collector_restored(tmp_path: Path):
    cfg = configuration.load(
        None, {"loop": {"duration_s": 1.0, "realtime": True}, "imu": {"mode": "poll"}}
    )
    policy = os.sched_getscheduler(0)
    affinity = os.sched_getaffinity(0)
    warned: list[str] = []
    result = running.run(
        cfg,
        tmp_path / "h.mcap",
        command_line="test",
        clock="sim",
        emulated_robot=EmulatedOptions(theta0_deg=5.0),
        warn=warned.append,
    )
    assert result.reason is None
    loop = [m for _, m in read_log(result.log_path).messages("/loop")]
    assert len(loop) == 100 and all(m["gc_in_cycle"] == 0 for m in loop)
    assert all(m["cpu_us"] > 0 and m["wake_late_us"] >= 0 for m in loop)
    assert gc.isenabled() and not gc.get_freeze_count()
    assert os.sched_getscheduler(0) == policy and os.sched_getaffinity(0) == affinity
    realtime_warnings = [w for w in warned if "[loop] realtime" in w]
    assert len(realtime_warnings) <= 1 and all("\n" not in w for w in realtime_warnings)


def test_a_collection_forced_inside_a_cycle_is_counted():
    collector = SlackCollector()
    with collector.frozen():
        assert not gc.isenabled()
        collector.cycle_started()
        gc.collect(0)
        collector.cycle_ended()
        gc.collect(0)  # in the slack: not counted
    assert collector.in_cycle == 1 and gc.isenabled()


def test_realtime_requests_are_undone_on_the_way_out():
    policy, affinity = os.sched_getscheduler(0), os.sched_getaffinity(0)
    with realtime_requested() as refused:
        assert all(isinstance(r, str) and r for r in refused)
        if not any("affinity" in r for r in refused):
            assert len(os.sched_getaffinity(0)) == 1
    assert os.sched_getscheduler(0) == policy and os.sched_getaffinity(0) == affinity


def _fifo_threads(pid: int) -> int:
    """How many of the process's threads run at SCHED_FIFO (policy field of /proc stat)."""
    count = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        fields = (task / "stat").read_text().rpartition(")")[2].split()
        count += fields[38] == str(os.SCHED_FIFO)  # field 41 of stat: the policy
    return count


def test_emulate_realtime_serves_the_devices_at_fifo_or_says_why_not():
    """``emulate --realtime`` (and ``run``'s emulated robot under ``[loop] realtime``): the
    devices' thread at SCHED_FIFO, seen from outside, or one warning line saying what the
    system refused."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "twip_hil", "emulate", "--realtime", "--duration", "5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        ports = json.loads(proc.stdout.readline())
        assert set(ports) == {"imu", "left", "right"}
        fifo = _fifo_threads(proc.pid)
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    warned = [line for line in err.splitlines() if "--realtime: the system refused" in line]
    assert fifo >= 1 or len(warned) == 1, (fifo, err)
    assert "Traceback" not in err


def test_devices_realtime_is_asked_only_when_requested_and_undone():
    from twip_hil.host.emulated import devices_realtime

    policy, affinity = os.sched_getscheduler(0), os.sched_getaffinity(0)
    with devices_realtime(False) as refused:
        assert refused == [] and os.sched_getscheduler(0) == policy
    with devices_realtime(True) as refused:
        if not any("SCHED_FIFO" in r for r in refused):
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
        assert os.sched_getaffinity(0) == affinity  # not pinned: the loop takes a CPU
    assert os.sched_getscheduler(0) == policy
