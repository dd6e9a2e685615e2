"""``twip-hil run``: open the robot's ports (real or emulated alike), record, run, report.

The same code path serves hardware and the emulated robot: it is handed device paths and
opens them with pyserial either way. Whatever happens, the recorder is finished and the
drives are left disabled before this returns. Stop signals are caught for the whole of it
(``signals``): SIGINT ends a run without a duration normally (exit 0, it runs "until
Ctrl-C"); SIGINT on a run with a duration, SIGTERM and SIGHUP end it as a fault.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from twip_hil import budget
from twip_hil.clock import Clock, RealClock, SimClock
from twip_hil.control import loading
from twip_hil.control.controller import Evaluating
from twip_hil.host import emulated, signals
from twip_hil.host.config import RunConfig
from twip_hil.host.drivers import (
    DeviceFault,
    EposDrive,
    EposLine,
    Exchange,
    Gx1Imu,
    ftdi_latency_timer_ms,
    open_port,
)
from twip_hil.host.loop import HostRobot, Runner
from twip_hil.host.status import StatusLine
from twip_hil.record.live import LiveView
from twip_hil.record.metadata import RunMetadata
from twip_hil.record.recorder import Recorder
from twip_hil.record.schemas import run_topics


@dataclass(frozen=True)
class RunResult:
    log_path: Path
    reason: str | None  # None: the run completed

    @property
    def exit_code(self) -> int:
        return 0 if self.reason is None else 1


def ports_of(config: RunConfig) -> dict[str, str]:
    """Role -> device path from the configuration (imu, left, right; or imu, drives)."""
    d = config.drives
    ports = {"imu": config.imu.port}
    if d.gateway_port:
        ports["drives"] = d.gateway_port
    else:
        ports |= {"left": d.left_port, "right": d.right_port}
    return {role: path for role, path in ports.items() if path}


def adapter_warnings(
    config: RunConfig,
    ports: dict[str, str],
    timer_ms_of: Callable[[str], int | None] = ftdi_latency_timer_ms,
) -> list[str]:
    """One line per drive line whose USB adapter's latency timer leaves the configured rate
    out of reach with the configured handshake (``budget.adapter_warning``)."""
    d = config.drives
    found = []
    for role in ("drives", "left", "right"):
        if role in ports:
            warning = budget.adapter_warning(
                ports[role],
                timer_ms_of(ports[role]),
                gateway=role == "drives",
                baud=d.baud,
                rate_hz=config.loop.rate_hz,
                pipelined=d.pipeline,
            )
            if warning is not None:
                found.append(f"{role}: {warning}")
    return found


def open_host_robot(
    config: RunConfig, clock: Clock, recorder: Recorder, ports: dict[str, str], opened: list[Any]
) -> HostRobot:
    """Open every port (tapped by the recorder) and build the drivers on them.

    Opened ports are appended to ``opened`` as they open, so the caller can close them
    whatever fails later.
    """
    d = config.drives
    for warning in adapter_warnings(config, ports):
        warnings.warn(warning, stacklevel=2)

    def serial_error(role: str, message: str) -> None:
        recorder.event("warning", f"serial_error/{role}", message)

    def tapped(role: str, baud: int) -> Any:
        port = open_port(ports[role], baud, role)
        opened.append(port)
        return recorder.tap(port, role)

    imu = Gx1Imu(
        tapped("imu", config.imu.baud),
        clock,
        mode=config.imu.mode,
        timeout_s=config.imu.timeout_s,
        calc_cycle=config.imu.calc_cycle,
    )
    if "drives" in ports:
        gateway = EposLine(
            tapped("drives", d.baud),
            "drives",
            retries=d.retries,
            on_error=serial_error,
            pipelined=d.pipeline,
            baud=d.baud,
        )
        lines = [gateway]
        left = EposDrive(gateway, "left", node_id=d.left_node, timeout_s=d.timeout_s)
        right = EposDrive(gateway, "right", node_id=d.right_node, timeout_s=d.timeout_s)
    else:
        # On its own line each drive is node 0: "the drive on this port".
        lines = [
            EposLine(
                tapped(role, d.baud),
                role,
                retries=d.retries,
                on_error=serial_error,
                pipelined=d.pipeline,
                baud=d.baud,
            )
            for role in ("left", "right")
        ]
        left = EposDrive(lines[0], "left", node_id=0, timeout_s=d.timeout_s)
        right = EposDrive(lines[1], "right", node_id=0, timeout_s=d.timeout_s)
    return HostRobot(imu, left, right, Exchange(clock, lines, imu))


@contextlib.contextmanager
def stop_on_signals(runner: Runner, until_ctrl_c: bool) -> Iterator[None]:
    """The caught stop signals (also SIGINT when it was ignored, as it is for a process a
    shell started in the background) end ``runner`` at its next step: SIGINT normally when
    ``until_ctrl_c``, anything else as a fault."""

    def stop(signum: int) -> None:
        name = signal.Signals(signum).name
        if signum == signal.SIGINT and until_ctrl_c:
            runner.request_stop(f"stopped by {name}", fault=False)
        else:
            runner.request_stop(f"interrupted by {name}")

    signals.listen(stop)
    try:
        yield
    finally:
        signals.listen(None)


@signals.caught()
def execute(
    config: RunConfig,
    clock: Clock,
    ports: dict[str, str],
    log_path: Path | None,
    metadata: RunMetadata,
    controller: Evaluating | None = None,
    *,
    dry_run: bool = False,
    truth: Callable[[], dict[str, float]] | None = None,
    warn: Callable[[str], None] | None = None,
    live: LiveView | None = None,
    early_warnings: list[str] | None = None,
) -> RunResult:
    """Run the loop against ``ports``, recording to ``log_path`` (None: a default name; and
    serving every message on ``live`` as it is logged). ``early_warnings`` came before the
    log existed (from the emulated robot's start): they are logged and shown like the
    devices' own. Stop signals are caught throughout, so none can cut the shutdown short.
    ``controller``: the one ``build_controller`` made of ``config``, built here if None."""
    if controller is None:
        controller, _ = build_controller(config)
    if live is not None:
        live.advertise(run_topics(list(ports), truth=truth is not None))
    recorder = Recorder(log_path, clock, metadata, mirror=live.publish if live else None)
    opened: list[Any] = []
    try:
        with warnings_to(recorder, warn):
            for message in early_warnings or ():
                warnings.warn(message, stacklevel=1)
            try:
                robot = open_host_robot(config, clock, recorder, ports, opened)
            except DeviceFault as exc:
                recorder.event("error", "fault", str(exc))
                return RunResult(recorder.close(), str(exc))
            runner = Runner(
                config,
                clock,
                robot,
                controller,
                recorder,
                dry_run=dry_run,
                truth=truth,
                status=StatusLine(),
            )
            with stop_on_signals(runner, until_ctrl_c=config.loop.duration_s is None):
                reason = runner.run()
    finally:
        for port in opened:
            with contextlib.suppress(Exception):
                port.close()
        final = recorder.close()
    return RunResult(final, recorder.failure or reason)


def build_controller(config: RunConfig) -> tuple[Evaluating, RunMetadata]:
    """``[loop] controller`` built with its ``[controller]`` options (for ``hinf``, the
    ``[weights]`` under them), and its record for the run metadata."""
    spec = config.loop.controller
    options = loading.options_for(spec, config.controller, config.weights)
    controller, source = loading.build(spec, config.params, config.loop.rate_hz, options)
    return controller, RunMetadata.for_controller(source, options)


@contextlib.contextmanager
def warnings_to(recorder: Recorder, echo: Callable[[str], None] | None) -> Iterator[None]:
    """Device warnings (a slow USB adapter, an unexpected drive model) go into the log's
    /events and, through ``echo``, to the user."""

    def show(message: Any, *args: Any, **kwargs: Any) -> None:
        recorder.event("warning", "warning", str(message))
        if echo is not None:
            echo(f"warning: {message}")

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        yield


@signals.caught()
def run(
    config: RunConfig,
    log_path: Path | None,
    *,
    command_line: str,
    clock: str = "real",
    dry_run: bool = False,
    emulated_robot: emulated.EmulatedOptions | None = None,
    warn: Callable[[str], None] | None = None,
    live: LiveView | None = None,
) -> RunResult:
    """``twip-hil run``: against the configured ports, or (``config.emulated``) the emulated
    robot built from ``emulated_robot``, on the ``real`` or ``sim`` clock; ``live``, if
    given, serves the run's topics while it runs. Stop signals are caught from the start.

    ValueError for an emulated robot that cannot be built as asked, and ControllerSpecError
    (a ValueError) for a controller that cannot: both before any port or log is opened.
    """
    controller, metadata = build_controller(config)
    ticker = SimClock() if clock == "sim" else RealClock()
    settings = config.to_dict()
    metadata = dataclasses.replace(
        metadata,
        command_line=command_line,
        config=settings,
        params=settings["params"],
        weights=settings["weights"],
        rate_hz=config.loop.rate_hz,
        emulated=config.emulated,
        dry_run=dry_run,
    )
    if not config.emulated:
        ports = ports_of(config)
        return execute(
            config,
            ticker,
            ports,
            log_path,
            dataclasses.replace(metadata, ports=ports),
            controller,
            dry_run=dry_run,
            warn=warn,
            live=live,
        )
    options = emulated_robot or emulated.EmulatedOptions()
    metadata = dataclasses.replace(metadata, emulated_robot=options.to_metadata())
    bauds = {"baud_imu": config.imu.baud, "baud_drives": config.drives.baud}
    if not ticker.simulated:
        # [loop] realtime asks for the emulated devices too: they stand for hardware, which
        # answers whatever else the machine is doing.
        realtime = config.loop.realtime
        with emulated.RobotProcess(
            options, config.params, **bauds, drives=config.drives, realtime=realtime
        ) as child:
            refused = (
                [
                    f"[loop] realtime: the system refused the emulated devices "
                    f"{', '.join(child.refused)}; they run without them"
                ]
                if child.refused
                else []
            )
            return execute(
                config,
                ticker,
                child.ports,
                log_path,
                dataclasses.replace(metadata, ports=child.ports),
                controller,
                dry_run=dry_run,
                truth=child.truth,
                warn=warn,
                live=live,
                early_warnings=refused,
            )
    # On the simulated clock the devices step with the loop: one process, deterministic.
    robot = emulated.build(options, config.params, ticker, **bauds, drives=config.drives)
    emulated.serve_promptly()
    with robot:
        return execute(
            config,
            ticker,
            robot.ports,
            log_path,
            dataclasses.replace(metadata, ports=robot.ports),
            controller,
            dry_run=dry_run,
            truth=emulated.truth_source(robot),
            warn=warn,
            live=live,
        )
