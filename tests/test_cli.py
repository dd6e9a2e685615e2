import subprocess
import sys

from twip_hil import __version__


def test_version_flag():
    out = subprocess.run(
        [sys.executable, "-m", "twip_hil", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"twip-hil {__version__}"


def test_help_lists_usage():
    out = subprocess.run(
        [sys.executable, "-m", "twip_hil", "--help"], capture_output=True, text=True, check=True
    )
    assert "Usage" in out.stdout


def test_every_command_help_fits_an_80_column_terminal():
    """The help keeps its line breaks (the fault grammar's table needs them), so in a
    paragraph of several lines, one longer than the terminal wraps mid-sentence."""
    import typer.main

    from twip_hil.cli import app

    commands = typer.main.get_command(app).commands  # type: ignore[attr-defined]
    for name, command in commands.items():
        summary, *paragraphs = (command.help or "").split("\n\n")
        assert "\n" not in summary.strip(), f"{name}: the command list shows a one-line summary"
        for paragraph in paragraphs:
            lines = paragraph.strip("\n").splitlines()
            for line in lines if len(lines) > 1 else []:
                assert len(line) <= 78, f"{name}: {line!r}"
