"""The ``twip-hil`` command line (typer). Each command delegates to the module that owns it."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from fakes import faults
from twip_hil import __version__
from twip_hil.errors import UsageError
from twip_hil.host import signals

app = typer.Typer(
    name="twip-hil",
    help="Hardware-in-the-loop bridge for a two-wheeled self-balancing robot: run the paper's "
    "H-infinity controller against real or emulated serial devices, and replay MCAP logs.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"twip-hil {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    ctx: typer.Context,
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """twip-hil."""
    if ctx.invoked_subcommand != "run":  # only a run ends safely on a caught stop signal
        signals.release()


def _fail(command: str, message: str, code: int) -> typer.Exit:
    """One line on stderr, then the exit status (1: fault, 2: bad usage or input)."""
    typer.echo(f"twip-hil {command}: {message}", err=True)
    return typer.Exit(code)


CONTROLLER_HELP = (
    "hinf, lqr, an installed plug-in's name, package.module:ATTR or path/to/file.py:ATTR "
    "(README: Your own controller)."
)
CONTROLLER_OPT_HELP = "An option of the controller, the value read as TOML. Repeatable."


def _controller_options(items: list[str] | None) -> dict[str, Any]:
    """``--controller-opt KEY=VALUE`` options; ControllerSpecError (a UsageError) if bad."""
    from twip_hil.control.loading import parse_option

    return dict(parse_option(item) for item in items or ())


@app.command()
def sim(
    theta0: Annotated[
        float | None,
        typer.Option(
            "--theta0", help="Initial inclination in degrees, from rest (default: the scenario's)."
        ),
    ] = None,
    duration: Annotated[
        float | None,
        typer.Option(
            "--duration", help="Simulated seconds, at most 3600 (default: the scenario's)."
        ),
    ] = None,
    rate: Annotated[float, typer.Option("--rate", help="Controller rate in Hz, 1..10000.")] = 100.0,
    phi_dot_ref: Annotated[
        float, typer.Option("--phi-dot-ref", help="Wheel angular velocity reference in rad/s.")
    ] = 0.0,
    push: Annotated[
        list[str] | None,
        typer.Option(
            "--push",
            metavar="T:TORQUE:DURATION",
            help="A disturbance torque tau_p: start s, N m, duration s. Repeatable; "
            "replaces the scenario's pushes.",
        ),
    ] = None,
    controller: Annotated[str, typer.Option("--controller", help=CONTROLLER_HELP)] = "hinf",
    controller_opt: Annotated[
        list[str] | None,
        typer.Option("--controller-opt", metavar="KEY=VALUE", help=CONTROLLER_OPT_HELP),
    ] = None,
    scenario: Annotated[
        str,
        typer.Option(
            "--scenario",
            help="fig3: 76 deg from rest, 10 s. fig4: 60 deg, six alternating pushes, 40 s.",
        ),
    ] = "fig3",
    log: Annotated[
        Path | None,
        typer.Option("--log", help="MCAP log to write (default: logs/run-YYYYmmdd-HHMMSS.mcap)."),
    ] = None,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print the run summary as JSON.")
    ] = False,
    plot: Annotated[
        Path | None,
        typer.Option("--plot", help="Also draw the paper's panels to this image (matplotlib)."),
    ] = None,
    dpi: Annotated[int, typer.Option("--dpi", help="Plot resolution, dots per inch.")] = 110,
    size: Annotated[
        str, typer.Option("--size", metavar="WxH", help="Plot size in inches.")
    ] = "11x6.5",
) -> None:
    """Simulate the robot under the controller on simulated time (no serial devices)."""
    from twip_hil import sim as simulation
    from twip_hil.plot import check_dpi, check_target, parse_size
    from twip_hil.record.recorder import LogWriteError

    try:
        config = simulation.config_for(
            scenario,
            theta0_deg=theta0,
            duration_s=duration,
            rate_hz=rate,
            phi_dot_ref_rad_s=phi_dot_ref,
            controller=controller,
            controller_options=_controller_options(controller_opt),
            pushes=push or [],
        )
        size_in, dpi = parse_size(size), check_dpi(dpi)
        if plot is not None:
            check_target(plot)
        trace, log_path = simulation.run_sim(config, log, command_line=_command_line())
    except UsageError as exc:
        raise _fail("sim", str(exc), 2) from None
    except LogWriteError as exc:
        raise _fail("sim", str(exc), 1) from None
    summary, _, unreadable = _summary(log_path, json_out)
    if summary:
        typer.echo(summary)
    if plot is not None:
        simulation.plot_trace(trace, config, plot, dpi=dpi, size_in=size_in)
        if not json_out:
            typer.echo(f"plot -> {plot}")
    if trace.fault is not None or unreadable:
        fault = f"fault at t = {trace.fault_t_s:.2f} s: {trace.fault}" if trace.fault else ""
        raise _fail("sim", "; ".join(filter(None, (fault, unreadable))), 1)


def _summary(
    log_path: Path, as_json: bool, failed: bool = False
) -> tuple[str, str | None, str | None]:
    """The summary ``run`` and ``sim`` print from their log and its rate warning, or why the
    log gives none."""
    from twip_hil.record.logread import LogError
    from twip_hil.record.readbar import reading_bar
    from twip_hil.record.summary import report_and_warning

    try:
        with reading_bar() as progress:
            return *report_and_warning(
                log_path, as_json=as_json, failed=failed, progress=progress
            ), None
    except LogError as exc:
        return "", None, f"no summary: {exc}"


RUN_HELP = """Run the controller against the robot's serial ports, or the emulated robot.

With no --port, the emulated robot (a 3DM-GX1 and two EPOS 24/5 on pty pairs,
backed by the paper's model) is started in a process of its own (with --clock
sim, in this one) and opened through the same serial code path as hardware.
Every run is recorded to MCAP. Exit status: 0 completed, 1 ended on a fault
(reason on stderr), 2 bad usage or input.
"""


@app.command(help=RUN_HELP)
def run(
    port: Annotated[
        list[str] | None,
        typer.Option(
            "--port",
            metavar="ROLE=DEVICE",
            help="A device line: imu, left, right, or drives (one EPOS as gateway to both "
            "drives by node id). Repeatable. None at all: the emulated robot.",
        ),
    ] = None,
    rate: Annotated[
        float | None, typer.Option("--rate", help="Loop rate in Hz, 1..1000 [100].")
    ] = None,
    duration: Annotated[
        float | None,
        typer.Option("--duration", help="Seconds to run, up to 1e6 (default: until Ctrl-C)."),
    ] = None,
    log: Annotated[
        Path | None,
        typer.Option("--log", help="MCAP log to write (default: logs/run-YYYYmmdd-HHMMSS.mcap)."),
    ] = None,
    config_file: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="TOML file with the sections loop, imu, drives, params, weights (every "
            "number's range: docs/configuration.md).",
        ),
    ] = None,
    theta0: Annotated[
        float | None,
        typer.Option("--theta0", help="Emulated robot only: initial inclination, -100..100 deg."),
    ] = None,
    clock: Annotated[
        str,
        typer.Option(
            "--clock",
            help="real, or sim (emulated robot only: deterministic, faster than real time; "
            "the IMU is polled).",
        ),
    ] = "real",
    fault: Annotated[
        list[str] | None,
        typer.Option(
            "--fault",
            metavar="SPEC",
            help="Emulated robot only: inject a fault, ROLE:KEY=VALUE[,...] "
            "(see `twip-hil emulate --help`). Repeatable.",
        ),
    ] = None,
    gateway: Annotated[
        bool, typer.Option("--gateway", help="Emulated robot only: both drives on one line.")
    ] = False,
    seed: Annotated[int, typer.Option("--seed", help="Emulated robot only: noise seed.")] = 0,
    dry_run: Annotated[
        bool,
        typer.Option("--dry-run", help="Read and compute, never enable a drive or set current."),
    ] = False,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print the run summary as JSON.")
    ] = False,
    print_config: Annotated[
        bool, typer.Option("--print-config", help="Print the effective configuration and exit.")
    ] = False,
    live: Annotated[
        str | None,
        typer.Option(
            "--live",
            metavar="[HOST:]PORT",
            help="Serve the run's topics to Foxglove (WebSocket) while it runs, e.g. 8765; "
            "loopback unless a host is given.",
        ),
    ] = None,
    controller: Annotated[
        str | None, typer.Option("--controller", metavar="SPEC", help=CONTROLLER_HELP)
    ] = None,
    controller_opt: Annotated[
        list[str] | None,
        typer.Option("--controller-opt", metavar="KEY=VALUE", help=CONTROLLER_OPT_HELP),
    ] = None,
) -> None:
    from twip_hil.host import config as configuration
    from twip_hil.host import probe as probing
    from twip_hil.host import run as running
    from twip_hil.host.emulated import EmulatedOptions

    overrides = _port_overrides(port or [])
    if rate is not None:
        overrides["loop"]["rate_hz"] = rate
    if duration is not None:
        overrides["loop"]["duration_s"] = duration
    if clock not in ("real", "sim"):
        raise _fail("run", f"bad --clock {clock!r}: real or sim", 2)
    if clock == "sim":
        overrides["imu"]["mode"] = "poll"
    if controller is not None:
        overrides["loop"]["controller"] = controller
    try:
        overrides["controller"] = _controller_options(controller_opt)
        cfg = configuration.load(config_file, overrides)
    except UsageError as exc:  # ConfigError, or a --controller-opt that is no KEY=VALUE
        raise _fail("run", str(exc), 2) from None
    if print_config:
        typer.echo(cfg.to_toml(), nl=False)
        return
    emulated_only = {
        "--clock sim": clock == "sim",
        "--fault": bool(fault),
        "--gateway": gateway,
        "--theta0": theta0 is not None,
    }
    if not cfg.emulated and any(emulated_only.values()):
        used = ", ".join(k for k, v in emulated_only.items() if v)
        raise _fail("run", f"{used}: only for the emulated robot (no --port)", 2)
    try:
        robot = EmulatedOptions(theta0 or 0.0, gateway, tuple(fault or ()), seed)
    except UsageError as exc:
        raise _fail("run", str(exc), 2) from None
    view = _live_view("run", live)
    try:
        probing.check_serial_ports(running.ports_of(cfg))
    except probing.PortError as exc:
        raise _fail("run", str(exc), 2) from None
    try:
        result = running.run(
            cfg,
            log,
            command_line=_command_line(),
            clock=clock,
            dry_run=dry_run,
            emulated_robot=robot,
            warn=lambda message: typer.echo(f"twip-hil run: {message}", err=True),
            live=view,
        )
    except UsageError as exc:
        raise _fail("run", str(exc), 2) from None
    finally:
        if view is not None:
            view.close()
            _report_live("run", view)
    failed = result.reason is not None
    summary, rate_warning, unreadable = _summary(result.log_path, json_out, failed)
    if summary:
        typer.echo(summary)
    if rate_warning is not None:
        typer.echo(f"twip-hil run: warning: {rate_warning}", err=True)
    if result.reason is not None or unreadable:
        raise _fail("run", "; ".join(filter(None, (result.reason, unreadable))), 1)


def _live_view(command: str, address: str | None):
    """The live view serving at ``address`` ([HOST:]PORT), announced on stderr; None if no
    address. Bad address or no foxglove-sdk: exit 2."""
    if address is None:
        return None
    from twip_hil.record import live

    try:
        view = live.LiveView(*live.parse_address(address))
    except UsageError as exc:
        raise _fail(command, str(exc), 2) from None
    typer.echo(f"twip-hil {command}: live view on {view.url} (Foxglove: open connection)", err=True)
    return view


def _report_live(command: str, view) -> None:
    """One line on stderr if the live view could not serve every message (the log has them)."""
    lost = []
    if view.dropped:
        lost.append(f"{view.dropped} dropped as its server fell behind")
    if view.errors:
        lost.append(f"{view.errors} lost as its server had ended")
    if lost:
        typer.echo(
            f"twip-hil {command}: live view: {', '.join(lost)} (all are in the log)", err=True
        )


def _play_live(log: Path, address: str, speed: float) -> None:
    """``replay --live``: the log's messages to Foxglove at ``speed`` times their pace."""
    import math

    from twip_hil.record import live
    from twip_hil.record.logread import LogError
    from twip_hil.record.readbar import reading_bar

    if not (math.isfinite(speed) and speed > 0):
        raise _fail("replay", f"bad --speed {speed}: a positive factor, e.g. 1 or 4", 2)
    try:
        host, port = live.parse_address(address)
    except UsageError as exc:
        raise _fail("replay", str(exc), 2) from None

    def ready(view: live.LiveView) -> None:
        typer.echo(f"twip-hil replay: playing to {view.url} at {speed:g}x (Ctrl-C stops)", err=True)

    try:
        with reading_bar() as progress:
            sent = live.replay_live(log, host, port, speed=speed, on_ready=ready, progress=progress)
    except LogError as exc:
        raise _fail("replay", str(exc), 2) from None
    except live.LiveUnavailable as exc:
        raise _fail("replay", str(exc), 2) from None
    except KeyboardInterrupt:
        typer.echo("twip-hil replay: playback stopped", err=True)
        return
    typer.echo(f"twip-hil replay: {sent} messages played", err=True)


def _port_overrides(items: list[str]) -> dict[str, dict]:
    """``--port ROLE=DEVICE`` options as configuration overrides (with empty loop, imu and
    drives sections for the other options)."""
    keys = {
        "imu": ("imu", "port"),
        "left": ("drives", "left_port"),
        "right": ("drives", "right_port"),
        "drives": ("drives", "gateway_port"),
    }
    overrides: dict[str, dict] = {"loop": {}, "imu": {}, "drives": {}}
    for item in items:
        role, sep, device = item.partition("=")
        if not sep or role not in keys or not device:
            raise _fail(
                "run",
                f"bad --port {item!r}: expected ROLE=DEVICE with ROLE one of "
                "imu, left, right, drives",
                2,
            )
        section, key = keys[role]
        if key in overrides[section]:
            raise _fail("run", f"--port {role}= given twice: one device per role", 2)
        overrides[section][key] = device
    return overrides


@app.command()
def replay(
    log: Annotated[Path, typer.Argument(help="An MCAP log (or an unfinished .mcap.active).")],
    verify: Annotated[
        bool,
        typer.Option(
            "--verify", help="Re-run the controller on the logged inputs; exit 1 on a mismatch."
        ),
    ] = False,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print the run summary as JSON.")
    ] = False,
    csv_dir: Annotated[
        Path | None,
        typer.Option(
            "--csv", help="Write one CSV per topic into this directory (its parent must exist)."
        ),
    ] = None,
    topics: Annotated[
        list[str] | None,
        typer.Option("--topic", metavar="TOPIC", help="With --csv: only this topic (repeatable)."),
    ] = None,
    plot: Annotated[
        Path | None, typer.Option("--plot", help="Draw the paper's panels to this image.")
    ] = None,
    start: Annotated[
        float | None, typer.Option("--start", help="Window start, seconds from the log start.")
    ] = None,
    end: Annotated[
        float | None, typer.Option("--end", help="Window end, seconds from the log start.")
    ] = None,
    weights: Annotated[
        str | None,
        typer.Option(
            "--weights",
            metavar="K=V,...",
            help="Counterfactual: the torque these H-infinity weights would have asked.",
        ),
    ] = None,
    controller: Annotated[
        str | None,
        typer.Option(
            "--controller",
            metavar="SPEC",
            help="Counterfactual: the torque this controller would have asked (a SPEC as for run).",
        ),
    ] = None,
    controller_opt: Annotated[
        list[str] | None,
        typer.Option(
            "--controller-opt",
            metavar="KEY=VALUE",
            help="Counterfactual: an option of the controller, read as TOML. Repeatable.",
        ),
    ] = None,
    live: Annotated[
        str | None,
        typer.Option(
            "--live",
            metavar="[HOST:]PORT",
            help="First play the log to Foxglove (WebSocket) at its recorded pace, e.g. 8765.",
        ),
    ] = None,
    speed: Annotated[
        float, typer.Option("--speed", help="With --live: times the recorded pace.")
    ] = 1.0,
    dpi: Annotated[int, typer.Option("--dpi", help="Plot resolution, dots per inch.")] = 110,
    size: Annotated[
        str, typer.Option("--size", metavar="WxH", help="Plot size in inches.")
    ] = "11x6.5",
) -> None:
    """Summarize, verify, export or plot a recorded run, from the log alone."""
    import json

    from twip_hil.plot import check_dpi, parse_size
    from twip_hil.record import replay as replaying
    from twip_hil.record.logread import LogError, Window, read_log
    from twip_hil.record.readbar import reading_bar

    try:
        size_in, dpi = parse_size(size), check_dpi(dpi)
        options = _controller_options(controller_opt) if controller_opt else None
    except UsageError as exc:
        raise _fail("replay", str(exc), 2) from None

    if live is not None:
        _play_live(log, live, speed)

    try:
        request = replaying.ReplayRequest(
            check=verify,
            csv_dir=csv_dir,
            csv_topics=topics or (),
            plot_path=plot,
            window=Window(start, end),
            weights=weights,
            controller=controller,
            controller_options=options,
            dpi=dpi,
            size_in=size_in,
        )
        with reading_bar() as progress:
            recorded = read_log(log, topics=request.topics, progress=progress)
        if notice := recorded.notice():
            typer.echo(notice, err=True)
        done = replaying.replay(recorded, request)
    except LogError as exc:
        raise _fail("replay", str(exc), 2) from None
    typer.echo(json.dumps(done.report()) if json_out else done.text())
    if (failed := done.verify_failure()) is not None:
        line, past_damage = failed  # a mismatch beyond what the file lost is no finding
        raise _fail("replay", line, 2 if past_damage else 1)


@app.command()
def recover(
    log: Annotated[Path, typer.Argument(help="An unfinished (.active) or truncated MCAP log.")],
    out: Annotated[
        Path | None,
        typer.Option("-o", "--out", help="Output (default: NAME.mcap for NAME.mcap.active)."),
    ] = None,
) -> None:
    """Salvage a log into a finished one: exit 0 nothing lost, 3 records dropped, 1 nothing."""
    from twip_hil.record.logread import LogError
    from twip_hil.record.recover import recover as salvage

    try:
        done = salvage(log, out)
    except LogError as exc:
        raise _fail("recover", str(exc), 2) from None
    if done.out is None:
        raise _fail("recover", f"nothing could be recovered: {done.notice}", 1)
    if done.notice:
        typer.echo(done.notice, err=True)
    typer.echo(done.line())
    raise typer.Exit(3 if done.lost else 0)


EMULATE_HELP = f"""Serve the emulated robot on pty pairs for any serial client.

A 3DM-GX1 and two EPOS 24/5 speak their wire protocols, backed by the paper's
model running in real time.

Prints one JSON line {{"imu": PATH, "left": PATH, "right": PATH}} (with
--gateway: imu, drives) once the ports are ready, then serves until SIGINT or
SIGTERM or --duration. The robot is held at --theta0, at rest, until the first
current setpoint reaches an enabled drive, as a hand lets go once the motors
take over. Exit status: 0 stopped, 1 a device or the plant failed, 2 bad usage
or input.

--fault SPEC, repeatable. {faults.GRAMMAR}"""


@app.command(help=EMULATE_HELP)
def emulate(
    theta0: Annotated[
        float, typer.Option("--theta0", help="Initial inclination in degrees, + forward.")
    ] = 0.0,
    baud_imu: Annotated[
        int, typer.Option("--baud-imu", help="IMU line rate: 9600 to 115200.")
    ] = 38400,
    baud_drives: Annotated[
        int, typer.Option("--baud-drives", help="Drive line rate: 9600 to 115200.")
    ] = 115200,
    gateway: Annotated[
        bool,
        typer.Option("--gateway", help="One drive line reaching both drives by node id (1, 2)."),
    ] = False,
    fault: Annotated[
        list[str] | None,
        typer.Option("--fault", metavar="SPEC", help="Inject a fault (grammar above)."),
    ] = None,
    duration: Annotated[
        float | None,
        typer.Option("--duration", min=0.0, help="Seconds to serve (default: until a signal)."),
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the IMU noise and line faults.")] = 0,
    realtime: Annotated[
        bool,
        typer.Option(
            "--realtime",
            help="Serve the devices at SCHED_FIFO with memory locked, as [loop] realtime "
            "asks for the loop (warns in one line where the system refuses).",
        ),
    ] = False,
) -> None:
    import json
    import signal
    import threading

    from twip_hil.host import emulated
    from twip_hil.host.config import EPOS_BAUDS, GX1_BAUDS

    for option, baud, bauds in (
        ("--baud-imu", baud_imu, GX1_BAUDS),
        ("--baud-drives", baud_drives, EPOS_BAUDS),
    ):
        if baud not in bauds:
            choices = ", ".join(map(str, bauds))
            raise _fail("emulate", f"bad {option} {baud}: the device runs at {choices}", 2)

    def ready(ports: dict[str, str]) -> None:
        typer.echo(json.dumps(ports))
        sys.stdout.flush()

    stop = threading.Event()
    handlers = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        error = emulated.serve(
            emulated.EmulatedOptions(theta0, gateway, tuple(fault or ()), seed),
            baud_imu=baud_imu,
            baud_drives=baud_drives,
            duration_s=duration,
            stop=stop,
            on_ready=ready,
            realtime=realtime,
            on_refused=lambda refused: typer.echo(
                f"twip-hil emulate: warning: --realtime: the system refused {', '.join(refused)}; "
                "the devices run without them",
                err=True,
            ),
        )
    except UsageError as exc:
        raise _fail("emulate", str(exc), 2) from None
    except OSError as exc:
        raise _fail("emulate", f"cannot create the ports: {exc}", 1) from None
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    if error is not None:
        raise _fail("emulate", f"stopped on an error: {error!r}", 1)


@app.command()
def ports(
    json_out: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
) -> None:
    """List the serial ports: device, description, VID:PID, serial number, FTDI latency timer."""
    import dataclasses
    import json

    from twip_hil.host.probe import list_serial_ports

    found = list_serial_ports()
    if json_out:
        typer.echo(json.dumps([dataclasses.asdict(p) for p in found]))
        return
    typer.echo("\n".join(p.line() for p in found) if found else "no serial ports found")


PROBE_HELP = """Identify what is on each serial line, read-only.

Each line is tried for a 3DM-GX1 (its stream stopped, firmware and serial
read; 38400 baud, then its other rates) and for an EPOS (identity objects read
at node 0 and each node id of --nodes; 115200, then the other EPOS rates).
Never enables a drive or writes a setting. With no PORT, every port `twip-hil
ports` lists. --write-config refuses a FILE that exists unless --force. Exit
status: 0 every line probed, 1 a line could not be opened or --write-config
could not tell the roles, 2 bad usage (an existing FILE among it).
"""


@app.command(help=PROBE_HELP)
def probe(
    port: Annotated[list[str] | None, typer.Argument(help="Serial devices to probe.")] = None,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print a JSON list, one object per port.")
    ] = False,
    write_config: Annotated[
        Path | None,
        typer.Option("--write-config", help="Write the TOML `run --config` takes, roles guessed."),
    ] = None,
    force: Annotated[
        bool,
        typer.Option("--force", help="With --write-config: replace a file already there."),
    ] = False,
    nodes: Annotated[
        str, typer.Option("--nodes", help="EPOS node ids to ask for, e.g. 1-9 or 1,2.")
    ] = "1-9",
) -> None:
    import json

    from twip_hil.host import probe as probing

    try:
        node_ids = probing.parse_nodes(nodes)
    except UsageError as exc:
        raise _fail("probe", str(exc), 2) from None
    if (
        write_config is not None
        and not force
        and (write_config.exists() or write_config.is_symlink())
    ):
        raise _fail("probe", f"{write_config} exists: give --force to replace it", 2)
    if write_config is not None and not write_config.parent.is_dir():
        raise _fail("probe", f"cannot write {write_config}: no directory {write_config.parent}", 2)
    paths = port or [p.device for p in probing.list_serial_ports()]
    reports = probing.probe(paths, node_ids)
    if json_out:
        typer.echo(json.dumps([r.to_json() for r in reports]))
    else:
        typer.echo("\n".join(r.line() for r in reports) if reports else "no serial ports found")
    unopened = [r.port for r in reports if r.error is not None]
    if write_config is not None:
        try:
            probing.write_config(write_config, reports, overwrite=force)
        except FileExistsError:
            raise _fail("probe", f"{write_config} exists: give --force to replace it", 2) from None
        except OSError as exc:
            raise _fail("probe", f"no config written: {exc.strerror or exc}", 1) from None
        except probing.RolesUnclear as exc:
            raise _fail("probe", f"no config written: {exc}", 1) from None
        if not json_out:
            typer.echo(f"config -> {write_config}")
    if unopened:
        raise _fail("probe", f"could not open {', '.join(unopened)}", 1)


SWEEP_HELP = """Run a campaign of simulated runs: the grid (or a Latin hypercube) of the axes.

Each sample is the simulation `sim` runs, the plant perturbed, the controller
at the nominal model. Axes: NAME=START:STOP:STEP or NAME=V1,V2,... over the
inputs theta0_deg, theta_dot0, phi_dot0, motor_torque_limit_Nm, rate_hz,
delay_ms, gyro_noise, quantize, err_m, err_Mr, err_l, err_r, err_Ip, err_Ir,
err_k, push_Nm, push_t_s, push_s, phi_dot_ref, controller and the weights w1s,
w1r, w2r, wus, wur, gamma, each within the range sim or the configuration
gives it; at most 1,000,000 samples. Runs on every core, or on a Dask cluster
with --scheduler. Exit status: 0 done, 1 it failed or was interrupted
(the --out file keeps the finished batches, if any), 2 bad usage or input.
"""


@app.command(help=SWEEP_HELP)
def sweep(
    spec_file: Annotated[
        Path | None,
        typer.Option("--spec", help="TOML: duration, boundary and the tables set, axes, random."),
    ] = None,
    axis: Annotated[
        list[str] | None,
        typer.Option("--axis", metavar="NAME=START:STOP:STEP|NAME=V1,V2", help="Repeatable."),
    ] = None,
    random: Annotated[
        int | None, typer.Option("--random", help="N Latin-hypercube samples over the axes.")
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Sampling and noise seed [0].")] = None,
    setting: Annotated[
        list[str] | None, typer.Option("--set", metavar="NAME=VALUE", help="A fixed input.")
    ] = None,
    duration: Annotated[
        float | None,
        typer.Option("--duration", help="Simulated seconds per sample, at most 3600 [10]."),
    ] = None,
    boundary: Annotated[
        str | None,
        typer.Option("--boundary", help="theta0_deg or push_Nm: its largest recoverable value."),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Parquet file, rewritten as batches finish.")
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option("--workers", help="Local processes, 1 to 4 per core (default: one per core)."),
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler", help="A Dask scheduler: tcp://HOST:PORT, tls://HOST:PORT or HOST:PORT."
        ),
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Skip the samples already in --out.")
    ] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    plot: Annotated[
        Path | None, typer.Option("--plot", help="Draw the workspace map to this image.")
    ] = None,
) -> None:
    import json
    from concurrent.futures import BrokenExecutor

    from twip_hil.campaign import spec as campaign
    from twip_hil.campaign import sweep as sweeping
    from twip_hil.plot import check_target

    try:
        spec = campaign.build(
            spec_file,
            axes=axis or [],
            settings=setting or [],
            random=random,
            seed=seed,
            duration_s=duration,
            boundary=boundary,
        )
        if plot is not None:
            sweeping.plot_axes(spec)
            check_target(plot)
        result = sweeping.run_sweep(
            spec,
            out=out,
            resume=resume,
            workers=workers,
            scheduler=scheduler,
            progress=not json_out,
        )
    except UsageError as exc:
        raise _fail("sweep", str(exc), 2) from None
    except KeyboardInterrupt:
        if out is None:
            kept = ""
        elif out.exists():
            kept = f"; {out} holds the finished batches (--resume continues)"
        else:
            kept = f"; nothing was written to {out} (no batch had finished)"
        raise _fail("sweep", f"interrupted{kept}", 1) from None
    except (BrokenExecutor, OSError) as exc:
        raise _fail("sweep", f"failed: {exc}", 1) from None
    typer.echo(json.dumps(result.summary()) if json_out else sweeping.report(result, out))
    if plot is not None:
        sweeping.plot_workspace(result, spec, plot)
        if not json_out:
            typer.echo(f"plot -> {plot}")


def _command_line() -> str:
    """The command line as typed, for the log's metadata."""
    import shlex

    return shlex.join(["twip-hil", *sys.argv[1:]])


def main() -> None:
    """The console script. Output that cannot be written (stdout on a full disk, /dev/full)
    is one line and exit 2, not a traceback or an error at interpreter exit: every other
    write of ours (logs, CSV, plots) handles its own errors, so an OSError of this kind
    reaching here is the output's."""
    import errno
    import os

    output_errors = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO, errno.EPIPE}
    try:
        try:
            code = _invoke()
        finally:
            sys.stdout.flush()
    except OSError as exc:
        if exc.errno not in output_errors:
            raise
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nothing more to flush
        typer.echo(f"twip-hil: cannot write the output: {exc.strerror or exc}", err=True)
        raise SystemExit(2) from None
    raise SystemExit(code)


def _invoke() -> int:
    """The typer app, with its usage errors (``--rate abc``, an unknown option) as one line on
    stderr and exit 2, like every other bad input, instead of a boxed block. typer carries
    its own copy of click, so its usage errors are known by their shape (a message and an
    exit status), not by a class imported from click."""
    try:
        code = app(prog_name="twip-hil", standalone_mode=False)
    except typer.Abort:
        typer.echo("twip-hil: aborted", err=True)
        return 1
    except Exception as exc:
        if not (hasattr(exc, "format_message") and isinstance(getattr(exc, "exit_code", 0), int)):
            raise
        if type(exc).__name__ == "NoArgsIsHelpError":
            exc.show()  # the help, as ``twip-hil`` alone has always printed
            return exc.exit_code
        ctx = getattr(exc, "ctx", None)
        where = ctx.command_path if ctx is not None else "twip-hil"
        typer.echo(f"{where}: {exc.format_message()} (see {where} --help)", err=True)
        return exc.exit_code
    return code if isinstance(code, int) else 0
