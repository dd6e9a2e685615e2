"""The live view's server process: where it cannot serve it says so in one line before the
run starts, it runs at a lower priority (a positive nice value, not SCHED_IDLE: a busy
machine never serves that), it never outlives its host, and a full socket to it
drops and counts batches rather than hold up the recorder.

Waits below are bounded loops on a state (a process ended), never timing assertions.
"""

import contextlib
import fcntl
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import termios
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from twip_hil.clock import SimClock
from twip_hil.record import live, liveserver
from twip_hil.record.live import BATCH_MESSAGES, LiveUnavailable, LiveView
from twip_hil.record.logread import read_log
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.recorder import Recorder


@pytest.fixture
def taken_port():
    """A loopback port something else listens on."""
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        yield holder.getsockname()[1]


def _ended(pid: int, within_s: float = 20.0) -> bool:
    """Whether process ``pid`` has ended (or is a zombie), or does within ``within_s``."""
    deadline = time.monotonic() + within_s
    while True:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except FileNotFoundError:
            return True
        if state in ("Z", "X"):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)


def test_a_taken_port_is_one_line_before_anything_starts(taken_port):
    with pytest.raises(LiveUnavailable) as caught:
        LiveView("127.0.0.1", taken_port)
    text = str(caught.value)
    assert text.startswith(f"cannot serve the live view on 127.0.0.1:{taken_port}: ")
    assert "\n" not in text and "in use" in text


@pytest.mark.parametrize("command", ["run", "replay"])
def test_the_cli_refuses_a_taken_port_in_one_line_and_exit_2(tmp_path, taken_port, command):
    log = tmp_path / "x.mcap"
    if command == "run":
        args = ["run", "--clock", "sim", "--duration", "1", "--log", str(log)]
    else:
        with Recorder(log, SimClock(), RunMetadata()) as rec:
            rec.write("/control", {"theta_rad": 0.0})
        args = ["replay", str(log)]
    out = subprocess.run(
        [sys.executable, "-m", "twip_hil", *args, "--live", f"127.0.0.1:{taken_port}"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    assert out.stderr.count("\n") == 1 and f"127.0.0.1:{taken_port}" in out.stderr
    if command == "run":
        assert not log.exists() and not live_path(log).exists()  # refused before the run


def _ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
    except OSError:
        return False
    return True


@pytest.mark.skipif(not _ipv6_loopback(), reason="no IPv6 loopback here")
@pytest.mark.parametrize("address", ["[::1]:0", "::1:0"])
def test_an_ipv6_address_is_announced_in_brackets(tmp_path, address):
    out = subprocess.run(
        [sys.executable, "-m", "twip_hil", "run", "--clock", "sim", "--duration", "0.3",
         "--log", str(tmp_path / "x.mcap"), "--json", "--live", address],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    announced = out.stderr.splitlines()[0]
    assert announced.startswith("twip-hil run: live view on ws://[::1]:"), announced
    port = announced.removeprefix("twip-hil run: live view on ws://[::1]:").split()[0]
    assert 0 < int(port) <= 65535


@pytest.mark.parametrize("address", ["[::1:8765", "::1]:8765"])
def test_an_unbalanced_bracket_is_a_bad_address(tmp_path, address):
    log = tmp_path / "x.mcap"
    out = subprocess.run(
        [sys.executable, "-m", "twip_hil", "run", "--clock", "sim", "--log", str(log),
         "--live", address],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr == f"twip-hil run: bad --live '{address}': expected [HOST:]PORT, e.g. 8765\n"
    assert not log.exists() and not live_path(log).exists()


def live_path(log: Path) -> Path:
    return log.with_name(log.name + ".active")


def test_no_foxglove_sdk_is_one_line(monkeypatch):
    real = live.importlib.util.find_spec
    monkeypatch.setattr(
        live.importlib.util, "find_spec", lambda name: None if name == "foxglove" else real(name)
    )
    with pytest.raises(LiveUnavailable) as caught:
        LiveView("127.0.0.1", 0)
    assert str(caught.value) == liveserver.NO_SDK
    assert "pip install 'twip-hil[live]'" in liveserver.NO_SDK


def test_a_server_that_cannot_import_the_sdk_says_so(tmp_path, monkeypatch):
    """The host finds the SDK but the server's interpreter cannot import it."""
    (tmp_path / "foxglove").mkdir()
    (tmp_path / "foxglove" / "__init__.py").write_text("raise ImportError('broken')\n")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    with pytest.raises(LiveUnavailable) as caught:
        LiveView("127.0.0.1", 0)
    assert str(caught.value) == liveserver.NO_SDK


def test_the_server_runs_niced_not_at_idle_priority():
    view = LiveView("127.0.0.1", 0)
    try:
        tasks = [int(t) for t in os.listdir(f"/proc/{view.pid}/task")]
        assert len(tasks) > 1  # the SDK's threads too
        for tid in tasks:
            assert os.sched_getscheduler(tid) == os.SCHED_OTHER, tid
            assert os.getpriority(os.PRIO_PROCESS, tid) >= liveserver.NICE > 0, tid
    finally:
        view.close()
    assert view._process.returncode == 0


HOST = textwrap.dedent(
    """
    import os, sys, time
    from twip_hil.record.live import LiveView
    view = LiveView("127.0.0.1", 0)
    if sys.argv[1] == "fork" and os.fork() == 0:  # a child holding a copy of the host's end
        time.sleep(60)
        os._exit(0)
    print(view.pid, view.port, flush=True)
    time.sleep(60)
    """
)


@pytest.mark.parametrize("holder", ["alone", "fork"])
def test_the_server_ends_when_its_host_is_killed(holder):
    """SIGKILL: no close, the host's end just goes (EOF); with a forked process still holding
    a copy of that end (the emulated robot is forked), the server sees its parent gone."""
    host = subprocess.Popen(
        [sys.executable, "-c", HOST, holder], stdout=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    try:
        pid, port = map(int, host.stdout.readline().split())
        host.kill()
        host.wait()
        assert _ended(pid), "the live server outlived its host"
        LiveView("127.0.0.1", port).close()  # and the port is free again
    finally:
        with contextlib.suppress(ProcessLookupError):  # alone: the group may be gone already
            os.killpg(host.pid, signal.SIGKILL)  # the forked holder


def test_ctrl_c_ends_the_run_and_its_server(tmp_path, wait_for_the_loop):
    """Ctrl-C reaches the whole process group; the server ignores it, the run finishes its
    log and then closes the view, which waits for the server to end."""
    run = subprocess.Popen(
        [sys.executable, "-m", "twip_hil", "run", "--clock", "sim", "--live", "127.0.0.1:0",
         "--log", str(tmp_path / "x.mcap"), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        for line in run.stderr:
            if "ws://" in line:
                break
        children = Path(f"/proc/{run.pid}/task/{run.pid}/children").read_text().split()
        assert len(children) == 1  # the live server (the simulated robot runs in the host)
        wait_for_the_loop(tmp_path / "x.mcap", run)
        os.killpg(run.pid, signal.SIGINT)
        stdout, stderr = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
    assert json.loads(stdout)["cycles"] > 0  # the log was finished and summarised
    # The server served to the end (a busy machine may throttle it: batches dropped, not lost)
    assert "lost as its server had ended" not in stderr
    assert _ended(int(children[0]), within_s=0)  # gone by the time its host had exited


def _stop(view: LiveView):
    os.kill(view.pid, signal.SIGSTOP)
    return view


def test_a_full_socket_drops_and_counts_whole_batches():
    """A stopped server reads nothing: once the socket is full every send is one batch
    dropped, counted message by message, and none of it waits."""
    view = _stop(LiveView("127.0.0.1", 0))
    batch = [("/control", b'{"theta_rad":0.0}', k + 1) for k in range(BATCH_MESSAGES)]
    try:
        sends = 0
        while view.dropped == 0:  # a send of BATCH_MESSAGES goes at once, whatever the time
            view.publish(list(batch))
            sends += 1
            assert sends < 10_000, "the socket never filled"
        assert view.dropped == BATCH_MESSAGES and sends > 1  # what came before did fit
        for n in range(2, 5):
            view.publish(list(batch))
            assert view.dropped == n * BATCH_MESSAGES
        assert view.errors == 0
    finally:
        os.kill(view.pid, signal.SIGCONT)
    _drained(view)  # a niced server on a busy machine takes its time: waited for, not assumed
    view.close()
    assert view._process.returncode == 0  # it caught up, then ended on the shut socket


def _drained(view: LiveView, within_s: float = 60.0) -> None:
    """Until the server has read every batch sent to it (the host end's send queue, SIOCOUTQ,
    is empty); a bounded wait on a state."""
    deadline = time.monotonic() + within_s
    while struct.unpack("i", fcntl.ioctl(view._sock, termios.TIOCOUTQ, b"\0" * 4))[0]:
        assert time.monotonic() < deadline, f"the server read nothing more for {within_s} s"
        time.sleep(0.05)


def test_a_stalled_server_never_holds_up_the_recorder(tmp_path):
    view = _stop(LiveView("127.0.0.1", 0))
    rec = Recorder(tmp_path / "x.mcap", SimClock(), RunMetadata(), mirror=view.publish)
    message = {"theta_rad": 0.0, "note": "x" * 1000}
    buffer_bytes = view._sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF)
    n = 4 * buffer_bytes // 1000  # several times what the socket holds
    try:
        for k in range(n):
            rec.write("/control", {**message, "theta_rad": k * 1e-3})
    finally:
        os.kill(view.pid, signal.SIGCONT)
        rec.close()
        view.close()
    assert read_log(tmp_path / "x.mcap").counts["/control"] == n  # the log has them all
    assert view.dropped > 0 and view.errors == 0


def test_a_closed_view_counts_what_it_could_not_send():
    view = LiveView("127.0.0.1", 0)
    view.close()
    view.close()  # idempotent
    view.publish([("/control", b"{}", 1), ("/loop", b"{}", 1)])
    assert (view.dropped, view.errors) == (0, 2)


def test_the_run_reports_what_the_live_view_lost(capsys):
    from twip_hil.cli import _report_live

    _report_live("run", SimpleNamespace(dropped=0, errors=0))
    assert capsys.readouterr().err == ""
    _report_live("run", SimpleNamespace(dropped=12, errors=3))
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "12 dropped" in err and "3 lost" in err


def test_a_batch_too_large_for_one_datagram_is_dropped_not_sent():
    view = LiveView("127.0.0.1", 0)
    try:
        view.play([("/control", b"x" * liveserver.MAX_DATAGRAM_BYTES, 1)])
        assert view.dropped == 1
    finally:
        view.close()
