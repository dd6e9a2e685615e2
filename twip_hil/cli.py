"""The ``twip-hil`` command line (typer). Each command delegates to the module that owns it."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from fakes import faults as fault_grammar
from twip_hil import __version__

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
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """twip-hil."""


def _fail(command: str, message: str, code: int) -> typer.Exit:
    """One line on stderr, then the exit status (1: fault, 2: bad usage or input)."""
    typer.echo(f"twip-hil {command}: {message}", err=True)
    return typer.Exit(code)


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
        typer.Option("--duration", help="Simulated seconds (default: the scenario's)."),
    ] = None,
    rate: Annotated[float, typer.Option("--rate", help="Controller rate in Hz.")] = 100.0,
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
    controller: Annotated[str, typer.Option("--controller", help="hinf or lqr.")] = "hinf",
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
) -> None:
    """Simulate the robot under the controller on simulated time (no serial devices)."""
    from twip_hil import sim as simulation
    from twip_hil.plot import PlotUnavailable, check_target
    from twip_hil.record.recorder import default_log_path
    from twip_hil.record.summary import report

    try:
        config = simulation.config_for(
            scenario,
            theta0_deg=theta0,
            duration_s=duration,
            rate_hz=rate,
            phi_dot_ref_rad_s=phi_dot_ref,
            controller=controller,
            pushes=push or [],
        )
        if plot is not None:
            check_target(plot)
    except (ValueError, PlotUnavailable) as exc:
        raise _fail("sim", str(exc), 2) from None
    log_path = log if log is not None else default_log_path()
    if log_path.exists():
        raise _fail("sim", f"{log_path} exists: give another --log", 2)
    try:
        trace, log_path = simulation.run_sim(config, log_path, command_line=_command_line())
    except OSError as exc:
        raise _fail("sim", f"cannot write the log: {exc}", 2) from None
    typer.echo(report(log_path, as_json=json_out))
    if plot is not None:
        simulation.plot_trace(trace, config, plot)
        if not json_out:
            typer.echo(f"plot -> {plot}")
    if trace.fault is not None:
        raise _fail("sim", f"fault at t = {trace.fault_t_s:.2f} s: {trace.fault}", 1)


RUN_HELP = """Run the controller against the robot's serial ports, or the emulated robot.

With no --port, the emulated robot (a 3DM-GX1 and two EPOS 24/5 on pty pairs, backed by the
paper's model) is started in this process and opened through the same serial code path as
hardware. Every run is recorded to MCAP. Exit status: 0 completed, 1 ended on a fault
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
    rate: Annotated[float | None, typer.Option("--rate", help="Loop rate in Hz [100].")] = None,
    duration: Annotated[
        float | None, typer.Option("--duration", help="Seconds to run (default: until Ctrl-C).")
    ] = None,
    log: Annotated[
        Path | None,
        typer.Option("--log", help="MCAP log to write (default: logs/run-YYYYmmdd-HHMMSS.mcap)."),
    ] = None,
    config_file: Annotated[
        Path | None,
        typer.Option(
            "--config", help="TOML file with the sections loop, imu, drives, params, weights."
        ),
    ] = None,
    theta0: Annotated[
        float, typer.Option("--theta0", help="Emulated robot only: initial inclination, deg.")
    ] = 0.0,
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
) -> None:
    from twip_hil.host import config as configuration
    from twip_hil.host import run as running
    from twip_hil.host.emulated import EmulatedOptions
    from twip_hil.record.recorder import default_log_path
    from twip_hil.record.summary import report_and_warning

    overrides = _port_overrides(port or [])
    if rate is not None:
        overrides["loop"]["rate_hz"] = rate
    if duration is not None:
        overrides["loop"]["duration_s"] = duration
    if clock not in ("real", "sim"):
        raise _fail("run", f"bad --clock {clock!r}: real or sim", 2)
    if clock == "sim":
        overrides["imu"]["mode"] = "poll"
    try:
        cfg = configuration.load(config_file, overrides)
    except configuration.ConfigError as exc:
        raise _fail("run", str(exc), 2) from None
    if print_config:
        typer.echo(cfg.to_toml(), nl=False)
        return
    emulated_only = {
        "--clock sim": clock == "sim",
        "--fault": bool(fault),
        "--gateway": gateway,
        "--theta0": theta0 != 0.0,
    }
    if not cfg.emulated and any(emulated_only.values()):
        used = ", ".join(k for k, v in emulated_only.items() if v)
        raise _fail("run", f"{used}: only for the emulated robot (no --port)", 2)
    log_path = log if log is not None else default_log_path()
    if log_path.exists():
        raise _fail("run", f"{log_path} exists: give another --log", 2)
    try:
        result = running.run(
            cfg,
            log_path,
            command_line=_command_line(),
            clock=clock,
            dry_run=dry_run,
            emulated_robot=EmulatedOptions(theta0, gateway, tuple(fault or ()), seed),
            warn=lambda message: typer.echo(f"twip-hil run: {message}", err=True),
        )
    except ValueError as exc:
        raise _fail("run", str(exc), 2) from None
    text, rate_warning = report_and_warning(result.log_path, as_json=json_out)
    typer.echo(text)
    if rate_warning is not None:
        typer.echo(f"twip-hil run: warning: {rate_warning}", err=True)
    if result.reason is not None:
        raise _fail("run", result.reason, 1)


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
        Path | None, typer.Option("--csv", help="Write one CSV per topic into this directory.")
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
            "--controller", help="Counterfactual: the torque hinf or lqr would have asked."
        ),
    ] = None,
) -> None:
    """Summarize, verify, export or plot a recorded run, from the log alone."""
    from twip_hil.record.replay import replay_command

    raise typer.Exit(
        replay_command(
            log,
            check=verify,
            as_json=json_out,
            csv_dir=csv_dir,
            plot_path=plot,
            start_s=start,
            end_s=end,
            weights=weights,
            controller=controller,
        )
    )


@app.command()
def recover(
    log: Annotated[Path, typer.Argument(help="An unfinished (.active) or truncated MCAP log.")],
    out: Annotated[
        Path | None,
        typer.Option("-o", "--out", help="Output (default: NAME.mcap for NAME.mcap.active)."),
    ] = None,
) -> None:
    """Salvage a log into a finished one: exit 0 nothing lost, 3 records dropped, 1 nothing."""
    from twip_hil.record.recover import recover_command

    raise typer.Exit(recover_command(log, out))


EMULATE_HELP = f"""Serve the emulated robot on pty pairs for any serial client.

A 3DM-GX1 and two EPOS 24/5 speak their wire protocols, backed by the paper's
model running in real time.

Prints one JSON line {{"imu": PATH, "left": PATH, "right": PATH}} (with
--gateway: imu, drives) once the ports are ready, then serves until SIGINT or
SIGTERM or --duration. The robot is held at --theta0 until a drive is first
enabled, as a hand lets go once the motors are live. Exit status: 0 stopped,
1 a device or the plant failed, 2 bad usage or input.

--fault SPEC, repeatable. {fault_grammar.__doc__.partition(chr(10) * 2)[2]}"""


@app.command(help=EMULATE_HELP)
def emulate(
    theta0: Annotated[
        float, typer.Option("--theta0", help="Initial inclination in degrees, + forward.")
    ] = 0.0,
    baud_imu: Annotated[int, typer.Option("--baud-imu", min=1, help="IMU line rate.")] = 38400,
    baud_drives: Annotated[
        int, typer.Option("--baud-drives", min=1, help="Drive line rate.")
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
) -> None:
    import json
    import signal
    import threading

    from twip_hil.host import emulated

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
        )
    except ValueError as exc:
        raise _fail("emulate", str(exc), 2) from None
    except OSError as exc:
        raise _fail("emulate", f"cannot create the ports: {exc}", 1) from None
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    if error is not None:
        raise _fail("emulate", f"stopped on an error: {error!r}", 1)


def _command_line() -> str:
    """The command line as typed, for the log's metadata."""
    import shlex

    return shlex.join(["twip-hil", *sys.argv[1:]])


def main() -> None:
    app()
