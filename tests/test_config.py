from pathlib import Path

import pytest

from twip_hil.host import config
from twip_hil.host.config import ConfigError


def test_defaults_follow_the_design_conventions():
    c = config.load()
    assert c.emulated
    assert (c.loop.rate_hz, c.imu.baud, c.drives.baud) == (100.0, 38400, 115200)
    assert (c.drives.left_polarity, c.drives.right_polarity) == (1, -1)
    assert (c.drives.left_node, c.drives.right_node) == (1, 2)
    assert c.loop.tilt_limit_deg == 100.0


def test_printed_config_reads_back_identically(tmp_path: Path):
    c = config.load(
        overrides={
            "loop": {"rate_hz": 50.0},
            "imu": {"port": "/dev/ttyS0"},
            "drives": {"gateway_port": "/dev/ttyS1"},
        }
    )
    path = tmp_path / "c.toml"
    path.write_text(c.to_toml())
    assert config.load(path) == c


def test_command_line_overrides_file(tmp_path: Path):
    path = tmp_path / "c.toml"
    path.write_text("[loop]\nrate_hz = 50\n[weights]\ngamma = 6\n")
    c = config.load(path, {"loop": {"rate_hz": 80.0}})
    assert c.loop.rate_hz == 80.0
    assert c.weights.gamma == 6.0


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[imu]\nbaud = 'fast'", "[imu] baud: expected an integer"),
        ("[imu]\nbaud = 12345", "[imu] baud must be one of"),
        ("[foo]\nx = 1", "unknown section [foo]"),
        ("[loop]\nrat_hz = 1", "unknown key 'rat_hz'"),
        ("[loop]\nrate_hz = 0", "rate_hz must be positive"),
        ("[loop]\ncontroller = 'pid'", "expected one of hinf, lqr"),
        ("[weights]\ngamma = 0.2", "gamma"),
        ("[params]\nm = -1", "[params] m must be positive"),
        ("[drives]\nright_polarity = 2", "right_polarity must be one of"),
        ("[drives]\ngateway_port = 'a'\nleft_port = 'b'", "not both"),
        ("[imu]\nport = '/dev/ttyS0'", "ports missing for left, right"),
        ("rate_hz = ", "not valid TOML"),
        # every wait on a device is bounded: a huge one would overflow select() mid-run
        ("[drives]\ncycle_timeout_s = 1e300", "cycle_timeout_s must be positive, at most 10 s"),
        ("[drives]\ntimeout_s = 11", "[drives] timeout_s must be positive, at most 10 s"),
        ("[drives]\nshutdown_timeout_s = 0.01", "shutdown_timeout_s must be 0.1 to 10 s"),
        ("[drives]\nshutdown_timeout_s = 1e300", "shutdown_timeout_s must be 0.1 to 10 s"),
        ("[imu]\ntimeout_s = 1e300", "[imu] timeout_s must be positive, at most 10 s"),
        ("[loop]\nrate_hz = 1e308", "rate_hz must be at most 10000"),
    ],
)
def test_bad_config_names_file_section_and_key(tmp_path: Path, text: str, needle: str):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        config.load(path)
    assert needle in str(err.value)
    assert str(path) in str(err.value)


def test_missing_file_is_a_config_error(tmp_path: Path):
    with pytest.raises(ConfigError, match="cannot read config file"):
        config.load(tmp_path / "absent.toml")
