"""The host's work per cycle, counted rather than timed: Python opcodes a cycle, by package,
beside the same loop's CPU time a cycle untraced and the kernel's floor of a handshake turn,
all measured in this run.

CPU time on a shared machine swings with its load (+-50 % from hour to hour here); the
opcodes a cycle executes do not, so a cut on the hot path shows in them whatever the machine
is doing. The loop runs in this process on the simulated clock against the emulated robot
(its devices in their own threads, which are not traced), as ``twip_hil.testing`` runs it:
the real drivers, the recorder and its taps, over ptys. Only ``Cycles._cycle`` is counted,
so set-up, shutdown and the collections between cycles are not.

    python -m benchmarks cycle [--cycles N]          (about 15 s)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import CodeType, FrameType
from typing import Any

from benchmarks.bench_loop import device_turns_per_cycle, turn_floor_us
from twip_hil.host import config as configuration
from twip_hil.host.emulated import EmulatedOptions
from twip_hil.host.loop.cycles import Cycles
from twip_hil.host.run import run
from twip_hil.record.logread import read_log

# Where an opcode is counted: the first of these its module's name starts with.
PACKAGES = (
    "protocols",
    "twip_hil.host",
    "twip_hil.record",
    "twip_hil.control",
    "twip_hil",
    "fakes",
)
OTHER = "other (standard library, pyserial, mcap)"

Tracer = Callable[[FrameType, str, Any], Any]


def package_of(module: str) -> str:
    return next((p for p in PACKAGES if module == p or module.startswith(p + ".")), OTHER)


class OpcodeCount:
    """Opcodes executed, by code object, while ``trace`` is the thread's ``sys.settrace``
    function; a counter per code object, made once, so a traced opcode costs one call."""

    def __init__(self) -> None:
        self.counts: Counter[CodeType] = Counter()
        self.modules: dict[CodeType, str] = {}
        self._counters: dict[CodeType, Tracer] = {}

    def trace(self, frame: FrameType, event: str, arg: Any) -> Tracer:
        code = frame.f_code
        counter = self._counters.get(code)
        if counter is None:
            counter = self._counters[code] = self._counter(code)
            self.modules[code] = frame.f_globals.get("__name__", "")
        frame.f_trace_opcodes = True
        return counter

    def _counter(self, code: CodeType) -> Tracer:
        counts = self.counts

        def count(frame: FrameType, event: str, arg: Any) -> Tracer:
            if event == "opcode":
                counts[code] += 1
            return count

        return count

    def by_package(self) -> Counter[str]:
        packages: Counter[str] = Counter()
        for code, n in self.counts.items():
            packages[package_of(self.modules[code])] += n
        return packages

    def by_function(self) -> Counter[str]:
        return Counter(
            {f"{self.modules[code]}.{code.co_qualname}": n for code, n in self.counts.items()}
        )


@contextmanager
def each_cycle(around: Callable[[Callable[[], None]], None]) -> Iterator[None]:
    """``Cycles._cycle`` run inside ``around(cycle)`` for the block's duration."""
    original = Cycles._cycle

    def wrapped(self: Cycles, *args: Any) -> None:
        around(lambda: original(self, *args))

    Cycles._cycle = wrapped  # type: ignore[method-assign]
    try:
        yield
    finally:
        Cycles._cycle = original  # type: ignore[method-assign]


def emulated_run(cycles: int, log: Path) -> Path:
    """``cycles`` cycles at 100 Hz against the emulated robot on the simulated clock, as
    ``twip_hil.testing.run_emulated`` runs them; the log's path."""
    config = configuration.load(
        None,
        {
            "loop": {"rate_hz": 100.0, "duration_s": cycles / 100.0},
            "imu": {"mode": "poll"},  # the simulated clock polls the IMU
        },
    )
    result = run(
        config,
        log,
        command_line="python -m benchmarks cycle",
        clock="sim",
        emulated_robot=EmulatedOptions(5.0),
    )
    if result.reason is not None:
        raise SystemExit(f"the run stopped: {result.reason}")
    return result.log_path


def traced(cycles: int, workdir: Path) -> tuple[OpcodeCount, int]:
    """(opcodes over the counted cycles, how many cycles)."""
    count = OpcodeCount()
    tracer = count.trace
    done = [0]

    def around(cycle: Callable[[], None]) -> None:
        sys.settrace(tracer)
        try:
            cycle()
        finally:
            sys.settrace(None)
        done[0] += 1

    with each_cycle(around):
        emulated_run(cycles, workdir / "traced.mcap")
    return count, done[0]


def untraced(cycles: int, workdir: Path) -> tuple[list[float], float]:
    """(thread CPU us of each cycle, handshake turns a cycle on the drive lines)."""
    cpu_us: list[float] = []

    def around(cycle: Callable[[], None]) -> None:
        t0 = time.thread_time()
        cycle()
        cpu_us.append(1e6 * (time.thread_time() - t0))

    with each_cycle(around):
        log = emulated_run(cycles, workdir / "untraced.mcap")
    turns = device_turns_per_cycle(read_log(log), len(cpu_us))
    return cpu_us, sum(turns.values())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=300, help="cycles of each run [300]")
    parser.add_argument("--top", type=int, default=0, help="also the N busiest functions [0]")
    args = parser.parse_args(argv)
    print(
        f"host work per cycle: {args.cycles} cycles at 100 Hz against the emulated robot on the "
        "simulated clock, in this process (the devices' threads not counted)"
    )
    with tempfile.TemporaryDirectory() as tmp:
        count, counted = traced(args.cycles, Path(tmp))
        cpu_us, turns = untraced(args.cycles, Path(tmp))
    floor_turn_us = turn_floor_us()
    total = sum(count.counts.values()) / counted
    print(f"Python opcodes per cycle: {total:,.0f}")
    for package, n in count.by_package().most_common():
        print(f"  {package:<42} {n / counted:8,.0f}  {100 * n / counted / total:5.1f} %")
    if args.top:
        print(f"the {args.top} busiest functions, opcodes per cycle (their own, not callees'):")
        for function, n in count.by_function().most_common(args.top):
            print(f"  {n / counted:8,.0f}  {function}")
    cpu_p50 = statistics.median(cpu_us)
    floor_us = turns * floor_turn_us
    print(
        f"CPU per cycle, untraced (the loop's thread): p50 {cpu_p50:.0f} us, "
        f"mean {statistics.fmean(cpu_us):.0f} us"
    )
    print(
        f"kernel floor: {turns:.1f} handshake turns a cycle x {floor_turn_us:.1f} us (a pty "
        f"write, select and read, no Python) = {floor_us:.0f} us"
    )
    print(f"CPU / floor = {cpu_p50 / floor_us:.1f} x  (issue 22 goal 3: <= 2 x)")


if __name__ == "__main__":
    main()
