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
