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
    assert c.loop.tilt_limit_deg == 90.0  # inside the ground contact (100 deg)
    assert (c.loop.arm_below_deg, c.loop.arm_timeout_s) == (80.0, 10.0)  # the paper's 76 arms


def test_printed_config_reads_back_identically(tmp_path: Path):
    c = config.load(
        overrides={
            "loop": {"rate_hz": 50.0, "arm_below_deg": 45.5, "arm_timeout_s": 120.0},
            "imu": {"port": "/dev/ttyS0"},
            "drives": {"gateway_port": "/dev/ttyS1"},
        }
    )
    path = tmp_path / "c.toml"
    path.write_text(c.to_toml())
    assert "arm_below_deg = 45.5\narm_timeout_s = 120.0\n" in c.to_toml()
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
        ("[loop]\nrate_hz = 0", "rate_hz must be within 1..1000 Hz"),
        ("[loop]\nrate_hz = 1e308", "rate_hz must be within 1..1000 Hz"),
        ("[drives]\ncycle_timeout_s = 1e300", "cycle_timeout_s must be positive, at most 10 s"),
        ("[params]\nefficiency = 1e-300", "efficiency must be within 0.01..1"),
        ("[params]\nefficiency = 0.1", "beyond the EPOS 24/5's 10 A"),
        ("[params]\nm = 1e300", "[params] m must be positive, at most 1000 kg"),
        ("[weights]\ngamma = 1e300", "gamma must be positive, at most 10000"),
        ("[drives]\nstatus_every = 100000000000000000000", "status_every must be within"),
        ("[loop]\ncontroller = 3", "expected a string"),
        ("[weights]\ngamma = 0.2", "gamma"),
        ("[params]\nm = -1", "[params] m must be positive"),
        ("[loop]\nrate_hz = nan", "expected a finite number"),
        ("[drives]\nright_polarity = 2", "right_polarity must be one of"),
        ("[drives]\ngateway_port = 'a'\nleft_port = 'b'", "not both"),
        ("[imu]\nport = '/dev/ttyS0'", "ports missing for left, right"),
        ("rate_hz = ", "not valid TOML"),
        # every wait on a device is bounded: a huge one would overflow select() mid-run
        ("[drives]\ncycle_timeout_s = 1e300", "cycle_timeout_s must be positive, at most 10 s"),
        ("[drives]\ntimeout_s = 11", "[drives] timeout_s must be positive, at most 10 s"),
        ("[drives]\nshutdown_timeout_s = 0.01", "shutdown_timeout_s must be within 0.1..10 s"),
        ("[drives]\nshutdown_timeout_s = 1e300", "shutdown_timeout_s must be within 0.1..10 s"),
        ("[imu]\ntimeout_s = 1e300", "[imu] timeout_s must be positive, at most 10 s"),
        ("[loop]\narm_timeout_s = 0", "[loop] arm_timeout_s must be positive, at most 3600 s"),
        ("[loop]\narm_timeout_s = 1e300", "arm_timeout_s must be positive, at most 3600 s"),
        ("[loop]\narm_below_deg = -5", "[loop] arm_below_deg must be positive, at most 100 deg"),
        # a limit beyond the ground never trips on a fallen robot (its reading stays below)
        ("[loop]\ntilt_limit_deg = 120", "[loop] tilt_limit_deg must be positive, at most 100 deg"),
        # armed beyond the tilt limit, the robot would be driven into the tilt fault
        ("[loop]\narm_below_deg = 90", "arm_below_deg must be below tilt_limit_deg"),
        ("[loop]\ntilt_limit_deg = 60", "arm_below_deg must be below tilt_limit_deg"),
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
    with pytest.raises(ConfigError, match=r"cannot read .*absent\.toml: No such file"):
        config.load(tmp_path / "absent.toml")


def test_a_value_out_of_range_is_blamed_on_the_layer_that_set_it(tmp_path: Path):
    with pytest.raises(ConfigError, match=r"^command line: \[loop\] rate_hz"):
        config.load(overrides={"loop": {"rate_hz": 0.0}})
    path = tmp_path / "c.toml"
    path.write_text("[loop]\nrate_hz = 5000\n")
    with pytest.raises(ConfigError, match=r"c.toml: \[loop\] rate_hz"):
        config.load(path, {"loop": {"rate_hz": 50.0}})
    path.write_text("[drives]\nframe_timeout_ms = 90\n")
    with pytest.raises(ConfigError, match=r"c.toml \+ command line: \[drives\] frame_timeout_ms"):
        config.load(path, {"drives": {"cycle_timeout_s": 0.08}})


def test_a_config_file_that_is_not_utf8_is_a_config_error(tmp_path: Path):
    path = tmp_path / "latin1.toml"
    path.write_bytes("[imu]\nport = '/dev/ttyS\xe9'\n".encode("latin-1"))
    with pytest.raises(ConfigError, match="not UTF-8 text"):
        config.load(path)


@pytest.mark.parametrize(
    "port", ["/dev/tty\nUSB0", 'a"b\\c', "tab\there", "del\x7f", "caf\u00e9", "\U0001f600"]
)
def test_printed_config_with_any_port_path_reads_back(tmp_path: Path, port: str):
    c = config.load(overrides={"imu": {"port": port}, "drives": {"gateway_port": "/dev/x"}})
    path = tmp_path / "c.toml"
    path.write_text(c.to_toml(), encoding="utf-8")
    assert config.load(path) == c
