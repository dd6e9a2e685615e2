"""The ``twip-hil`` command line (typer). Each command delegates to the module that owns it."""

from __future__ import annotations

import typer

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


def main() -> None:
    app()
