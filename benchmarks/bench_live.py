"""What the live view costs the control loop: the loop against the emulated robot in real time
with the live view off, on with no viewer, on with a viewer that reads everything, and on with
a viewer that has hung (subscribed, then never reads again); and the hand-over of one
write's batch of messages to the server, timed alone.

The CPU per cycle is the host process's (the loop's, the recorder's and the hand-over's);
the server's, in its own process at nice +10, is given beside it.

Each viewer is a separate process speaking the Foxglove WebSocket protocol over a raw socket
(below), so it takes nothing from this process. Rounds alternate the order of the variants;
medians over the rounds.

    python -m benchmarks live [--seconds S] [--rounds N] [--rate HZ]
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.bench_emulator import emulator
from benchmarks.bench_loop import noise_floor
from twip_hil.clock import RealClock
from twip_hil.host import config as configuration
from twip_hil.host.run import execute
from twip_hil.record.live import LiveView
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.summary import summarize

VARIANTS = ("off", "no viewer", "reading viewer", "hung viewer")


# -- a minimal Foxglove WebSocket viewer (RFC 6455 client frames, foxglove.sdk.v1) -----------


def _send_text(sock: socket.socket, text: str) -> None:
    payload, mask = text.encode(), os.urandom(4)
    n = len(payload)
    header = bytes([0x81]) + (
        bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
    )
    sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("closed")
        data += chunk
    return data


def _recv_frame(sock: socket.socket) -> tuple[int, bytes]:
    first, second = _recv_exact(sock, 2)
    n = second & 0x7F
    if n == 126:
        n = struct.unpack(">H", _recv_exact(sock, 2))[0]
    elif n == 127:
        n = struct.unpack(">Q", _recv_exact(sock, 8))[0]
    return first & 0x0F, _recv_exact(sock, n)


def viewer(url: str, mode: str) -> None:
    """Subscribe to every channel; ``read``: keep reading; ``hang``: stop reading for good
    once /control is subscribed."""
    host, port = url.removeprefix("ws://").rsplit(":", 1)
    sock = socket.create_connection((host, int(port)))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
        "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n".encode()
    )
    response = b""
    while b"\r\n\r\n" not in response:
        response += sock.recv(1)
    assert b" 101 " in response.split(b"\r\n")[0], response
    print("connected", flush=True)
    subscription = 0
    while True:
        opcode, payload = _recv_frame(sock)
        if opcode != 1:
            continue
        message = json.loads(payload)
        if message.get("op") != "advertise":
            continue
        subs = []
        for channel in message["channels"]:
            subscription += 1
            subs.append({"id": subscription, "channelId": channel["id"]})
        _send_text(sock, json.dumps({"op": "subscribe", "subscriptions": subs}))
        if mode == "hang" and any(c["topic"] == "/control" for c in message["channels"]):
            time.sleep(3600)


# -- the loop with each variant -------------------------------------------------------------


def trial(variant: str, rate_hz: float, seconds: float, workdir: Path) -> dict[str, float]:
    proc, ports = emulator()
    view = LiveView("127.0.0.1", 0) if variant != "off" else None
    viewers = []
    if variant in ("reading viewer", "hung viewer"):
        mode = "read" if variant == "reading viewer" else "hang"
        viewers.append(
            subprocess.Popen(
                [sys.executable, "-m", "benchmarks.bench_live", "--viewer", view.url, mode],
                stdout=subprocess.PIPE,
                text=True,
            )
        )
        assert viewers[0].stdout.readline().strip() == "connected"
    try:
        config = configuration.load(
            None,
            {
                "loop": {"rate_hz": rate_hz, "duration_s": seconds},
                "imu": {"port": ports["imu"]},
                "drives": {"left_port": ports["left"], "right_port": ports["right"]},
            },
        )
        log = workdir / f"live-{variant.replace(' ', '-')}-{time.monotonic_ns()}.mcap"
        server_cpu0_s = _cpu_s(view.pid) if view is not None else 0.0  # after its start-up
        cpu0 = time.process_time()
        result = execute(config, RealClock(), ports, log, RunMetadata(rate_hz=rate_hz), live=view)
        cpu_s = time.process_time() - cpu0
        server_cpu_s = _cpu_s(view.pid) - server_cpu0_s if view is not None else 0.0
    finally:
        for v in viewers:
            v.kill()
            v.wait()
        if view is not None:
            view.close()
        proc.send_signal(signal.SIGINT)
        proc.wait(10)
    s = summarize(result.log_path)
    cycles = s["cycles"]
    return {
        "achieved_hz": cycles / s["duration_s"] if s["duration_s"] else 0.0,
        "overrun_pct": 100 * s["overruns"] / cycles if cycles else 100.0,
        "p99_us": s["period_us"]["p99"],
        "cpu_us": 1e6 * cpu_s / cycles if cycles else float("nan"),
        "server_cpu_us": 1e6 * server_cpu_s / cycles if cycles else float("nan"),
        "fault": bool(result.reason),
    }


def _cpu_s(pid: int) -> float:
    """CPU time of process ``pid`` so far, summed over its threads (to the nanosecond, where
    /proc/PID/stat counts clock ticks)."""
    tasks = Path(f"/proc/{pid}/task")
    return sum(int((t / "schedstat").read_text().split()[0]) for t in tasks.iterdir()) / 1e9


def hand_over_us(mode: str | None, n: int = 2000) -> tuple[float, float]:
    """Median and mean time of one ``LiveView.publish`` of a cycle's end: the drives' commands
    and states, /control and /loop (what the recorder hands over in one write), at 1 kHz. The
    median is a call that only queues; the mean includes the sends among them."""
    view = LiveView("127.0.0.1", 0)
    control = json.dumps({"theta_rad": 0.1, "terms": {f"k{i}": 1.0 for i in range(14)}})
    batch = [(f"/drive/{side}/{kind}", b'{"current_mA":12.5}', 1)
             for side in ("left", "right") for kind in ("command", "state")]  # fmt: skip
    batch += [("/control", control.encode(), 1), ("/loop", control.encode(), 1)]
    view.publish(batch)
    viewer_proc = None
    if mode is not None:
        viewer_proc = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.bench_live", "--viewer", view.url, mode],
            stdout=subprocess.PIPE,
            text=True,
        )
        viewer_proc.stdout.readline()
        time.sleep(0.3)  # subscribed
    times = []
    try:
        for _ in range(n):
            t0 = time.perf_counter_ns()
            view.publish(batch)
            times.append(time.perf_counter_ns() - t0)
            time.sleep(0.001)  # at a loop's pace, not faster than the server drains
    finally:
        if viewer_proc is not None:
            viewer_proc.kill()
            viewer_proc.wait()
        view.close()
    return statistics.median(times) / 1000, statistics.fmean(times) / 1000


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--viewer", nargs=2, metavar=("URL", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.viewer:
        viewer(*args.viewer)
        return
    print("the live view's cost to the loop vs the emulated robot, real time")
    floor = noise_floor(args.rate, args.seconds)
    print(
        f"noise floor, a bare {args.rate:g} Hz sleep loop: {floor['hz']:.1f} Hz achieved, "
        f"{100 * floor['overruns']:.1f}% overruns"
    )
    for mode, label in ((None, "no viewer"), ("read", "reading viewer"), ("hang", "hung viewer")):
        median_us, mean_us = hand_over_us(mode)
        print(
            f"hand-over of one write's 6 messages, {label}: "
            f"{median_us:.1f} us median, {mean_us:.1f} us mean"
        )
    results: dict[str, list[dict[str, float]]] = {v: [] for v in VARIANTS}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            order = VARIANTS if r % 2 == 0 else tuple(reversed(VARIANTS))
            for variant in order:
                results[variant].append(trial(variant, args.rate, args.seconds, Path(tmp)))
    print(
        f"{args.rounds} rounds of {args.seconds:g} s at {args.rate:g} Hz, medians:\n"
        f"{'live view':>15} {'achieved Hz':>12} {'overruns':>9} {'p99 us':>8} "
        f"{'CPU us/cycle':>13} {'server CPU':>11} {'faults':>7}"
    )
    for variant, runs in results.items():

        def med(key: str, runs: list[dict[str, float]] = runs) -> float:
            return statistics.median(r[key] for r in runs)

        print(
            f"{variant:>15} {med('achieved_hz'):12.1f} {med('overrun_pct'):8.1f}% "
            f"{med('p99_us'):8.0f} {med('cpu_us'):13.0f} {med('server_cpu_us'):11.0f} "
            f"{sum(r['fault'] for r in runs):7d}"
        )
    print("each round's overruns (%), the spread the machine's load gives:")
    for variant, runs in results.items():
        print(f"{variant:>15} " + " ".join(f"{r['overrun_pct']:5.1f}" for r in runs))


if __name__ == "__main__":
    main()
