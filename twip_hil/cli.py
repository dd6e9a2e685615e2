"""The ``twip-hil`` command line (typer). Each command delegates to the module that owns it."""

from __future__ import annotations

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


def _serve_device_threads_promptly() -> None:
    """The emulated devices are threads of this process and pace bytes in ~0.1 ms steps:
    hand them the interpreter within 0.5 ms (not the default 5 ms), and on Linux cut the
    timer slack of this and every thread started after it from 50 us to 1 us, or each
    paced byte and handshake turn overshoots by that much (about 10 % of a transaction)."""
    import contextlib
    import ctypes
    import sys

    sys.setswitchinterval(0.0005)
    if sys.platform.startswith("linux"):
        pr_set_timerslack = 29
        with contextlib.suppress(OSError, AttributeError):  # no prctl: only time is lost
            ctypes.CDLL(None).prctl(pr_set_timerslack, 1000, 0, 0, 0)


def _default_log_path() -> Path:
    """``logs/run-YYYYmmdd-HHMMSS.mcap``, suffixed ``-2``, ``-3``... if that name is taken."""
    import time

    stem = time.strftime("run-%Y%m%d-%H%M%S")
    path = Path("logs") / f"{stem}.mcap"
    n = 1
    while path.exists() or path.with_name(path.name + ".active").exists():
        n += 1
        path = Path("logs") / f"{stem}-{n}.mcap"
    return path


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
    import dataclasses
    import json
    import shlex
    import sys

    from twip_hil import sim as simulation
    from twip_hil.plot import PlotUnavailable, check_target, plot_panels
    from twip_hil.replay import SUMMARY_TOPICS, read_log, render, summary_of

    if scenario not in simulation.SCENARIOS:
        known = ", ".join(simulation.SCENARIOS)
        raise _fail("sim", f"unknown scenario {scenario!r}: choose one of {known}", 2)
    changes: dict = {"rate_hz": rate, "phi_dot_ref_rad_s": phi_dot_ref, "controller": controller}
    if theta0 is not None:
        changes["theta0_deg"] = theta0
    if duration is not None:
        changes["duration_s"] = duration
    try:
        if push:
            changes["pushes"] = tuple(simulation.parse_push(p) for p in push)
        config = dataclasses.replace(simulation.SCENARIOS[scenario], **changes)
        if plot is not None:
            check_target(plot)
    except (ValueError, PlotUnavailable) as exc:
        raise _fail("sim", str(exc), 2) from None
    log_path = log if log is not None else _default_log_path()
    if log_path.exists():
        raise _fail("sim", f"{log_path} exists: give another --log", 2)

    command_line = shlex.join(["twip-hil", *sys.argv[1:]])
    try:
        trace, log_path = simulation.run_sim(config, log_path, command_line=command_line)
    except OSError as exc:
        raise _fail("sim", f"cannot write the log: {exc}", 2) from None
    recorded = read_log(log_path, topics=SUMMARY_TOPICS)
    summary = summary_of(recorded)  # what replay.summarize(log_path) gives, read once
    typer.echo(json.dumps(summary) if json_out else render(recorded, summary))
    if plot is not None:
        marks = [(p.start_s, f"push {p.torque_Nm:+g} N m") for p in config.pushes]
        if trace.fault_t_s is not None:
            marks.append((trace.fault_t_s, "fault"))
        saturated = any(a != s for a, s in zip(trace.tau_asked_Nm, trace.tau_Nm, strict=True))
        plot_panels(
            plot,
            trace.t_s,
            trace.theta_rad,
            trace.theta_dot_rad_s,
            trace.phi_dot_rad_s,
            trace.tau_Nm,
            marks=marks,
            extra_tau=("asked (unsaturated)", trace.tau_asked_Nm) if saturated else None,
        )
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
    import json
    import math
    import shlex
    import sys

    from twip_hil import config as configuration
    from twip_hil import run as running
    from twip_hil.clock import RealClock, SimClock
    from twip_hil.replay import SUMMARY_TOPICS, read_log, render, summary_of

    overrides: dict[str, dict] = {"loop": {}, "imu": {}, "drives": {}}
    if rate is not None:
        overrides["loop"]["rate_hz"] = rate
    if duration is not None:
        overrides["loop"]["duration_s"] = duration
    keys = {
        "imu": ("imu", "port"),
        "left": ("drives", "left_port"),
        "right": ("drives", "right_port"),
        "drives": ("drives", "gateway_port"),
    }
    for item in port or []:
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

    log_path = log if log is not None else _default_log_path()
    if log_path.exists():
        raise _fail("run", f"{log_path} exists: give another --log", 2)
    ticker = SimClock() if clock == "sim" else RealClock()
    metadata = {
        "command_line": shlex.join(["twip-hil", *sys.argv[1:]]),
        "config": cfg.to_dict(),
        "params": cfg.to_dict()["params"],
        "weights": cfg.to_dict()["weights"],
        "controller": cfg.loop.controller,
        "rate_hz": repr(cfg.loop.rate_hz),
        "emulated": json.dumps(cfg.emulated),
        "dry_run": json.dumps(dry_run),
    }

    def warn(message: str) -> None:
        typer.echo(f"twip-hil run: {message}", err=True)

    if cfg.emulated:
        import functools

        from fakes.robot import EmulatedRobot
        from twip_hil.model import rk4_step
        from twip_hil.recorder import truth_message

        try:
            specs = fault_grammar.parse_faults(fault or []).values()
            robot = EmulatedRobot(
                functools.partial(rk4_step, cfg.params),
                ticker,
                theta0_rad=math.radians(theta0),
                baud_imu=cfg.imu.baud,
                baud_drives=cfg.drives.baud,
                gateway=gateway,
                faults=specs,
                seed=seed,
                hold=True,
            )
        except ValueError as exc:
            raise _fail("run", str(exc), 2) from None
        _serve_device_threads_promptly()
        metadata["emulated_robot"] = {
            "theta0_deg": theta0,
            "gateway": gateway,
            "faults": fault or [],
            "seed": seed,
        }

        def truth() -> dict[str, float]:
            s = robot.world.snapshot()
            return truth_message(
                phi_rad=s.phi_rad,
                theta_rad=s.theta_rad,
                phi_dot_rad_s=s.phi_dot_rad_s,
                theta_dot_rad_s=s.theta_dot_rad_s,
                tau_Nm=s.tau_Nm,
                tau_push_Nm=s.tau_push_Nm,
            )

        with robot:
            metadata["ports"] = robot.ports
            result = running.execute(
                cfg,
                ticker,
                robot.ports,
                log_path,
                metadata,
                dry_run=dry_run,
                truth=truth,
                warn=warn,
            )
    else:
        ports = running.ports_of(cfg)
        metadata["ports"] = ports
        result = running.execute(cfg, ticker, ports, log_path, metadata, dry_run=dry_run, warn=warn)

    recorded = read_log(result.log_path, topics=SUMMARY_TOPICS)
    summary = summary_of(recorded)
    typer.echo(json.dumps(summary) if json_out else render(recorded, summary))
    if result.reason is not None:
        raise _fail("run", result.reason, 1)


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
    from twip_hil.replay import replay_command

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
    from twip_hil.recover import recover_command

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
    import functools
    import json
    import math
    import signal
    import sys
    import threading
    import time

    from fakes.robot import EmulatedRobot
    from twip_hil.clock import RealClock
    from twip_hil.model import TwipParams, rk4_step

    if not (math.isfinite(theta0) and abs(theta0) <= 100.0):
        raise _fail("emulate", f"bad --theta0 {theta0}: within +-100 degrees", 2)
    stop = threading.Event()
    handlers = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            robot = EmulatedRobot(
                functools.partial(rk4_step, TwipParams()),
                RealClock(),
                theta0_rad=math.radians(theta0),
                baud_imu=baud_imu,
                baud_drives=baud_drives,
                gateway=gateway,
                faults=fault_grammar.parse_faults(fault or []).values(),
                seed=seed,
                hold=True,
            )
        except ValueError as exc:
            raise _fail("emulate", str(exc), 2) from None
        except OSError as exc:
            raise _fail("emulate", f"cannot create the ports: {exc}", 1) from None
        _serve_device_threads_promptly()
        with robot:
            typer.echo(json.dumps(robot.ports))
            sys.stdout.flush()
            end_s = math.inf if duration is None else time.monotonic() + duration
            while robot.error is None and not stop.wait(min(0.2, end_s - time.monotonic())):
                if time.monotonic() >= end_s:
                    break
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    if robot.error is not None:
        raise _fail("emulate", f"stopped on an error: {robot.error!r}", 1)


def main() -> None:
    app()
