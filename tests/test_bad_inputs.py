"""Bad input, bad places and a failing disk: one line on stderr and an exit status, never a
traceback or a hang. One row per case: the command, what is arranged first (and, for a few,
what happens while it runs), the exit status, a piece of the line, and a time limit."""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from twip_hil.host import config

CLI = [sys.executable, "-m", "twip_hil"]
PR_CAPBSET_DROP = 24
DAC_CAPABILITIES = (1, 2)  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH: root ignores permissions


@dataclass(frozen=True)
class Row:
    """``args`` may name ``{dir}`` (the row's own directory) and ``{log}`` (a finished log)."""

    args: tuple[str, ...]
    code: int
    needle: str
    setup: Callable[[Path], None] = lambda d: None
    during: Callable[[Path], None] | None = None  # run while the command runs
    unprivileged: bool = False  # permissions must bind, also for root
    file_limit: int | None = None  # RLIMIT_FSIZE: writes past it fail, like a full disk
    stdout: str | None = None  # a file to write stdout to (default: a pipe)
    no_log: bool = False  # nothing may be created under the row's logs/ nor as x.mcap
    absent: tuple[str, ...] = ()  # paths in the row's directory that must not exist after
    timeout_s: float = 30.0
    env: dict[str, str] = field(default_factory=dict)


def _fifo(name: str) -> Callable[[Path], None]:
    return lambda d: os.mkfifo(d / name)


def _symlink_to_zero(name: str) -> Callable[[Path], None]:
    return lambda d: os.symlink("/dev/zero", d / name)


def _write(name: str, data: bytes | str) -> Callable[[Path], None]:
    def make(d: Path) -> None:
        path = d / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data if isinstance(data, bytes) else data.encode())

    return make


def _read_only(name: str) -> Callable[[Path], None]:
    def make(d: Path) -> None:
        (d / name).mkdir()
        (d / name).chmod(0o555)

    return make


def _remove_dir_once_logging(name: str) -> Callable[[Path], None]:
    """Remove the directory ``name`` once the run has been logging into it for a while."""

    def act(d: Path) -> None:
        deadline = time.monotonic() + 30.0
        while not list((d / name).glob("*.active")) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        shutil.rmtree(d / name)

    return act


def _read_only_cwd(d: Path) -> None:
    d.chmod(0o555)


RUN_SIM = ("run", "--clock", "sim", "--duration", "0.3")
PORTS_MISSING = (
    "--port",
    "imu=/dev/nope-i",
    "--port",
    "left=/dev/nope-l",
    "--port",
    "right=/dev/nope-r",
)

ROWS: dict[str, Row] = {
    # -- the command line's own parsing: one line, not a block
    "run --rate abc": Row(("run", "--rate", "abc"), 2, "twip-hil run: Invalid value for '--rate'"),
    "run --no-such-option": Row(("run", "--no-such-option"), 2, "No such option"),
    "replay without a log": Row(("replay",), 2, "twip-hil replay: Missing argument"),
    "no such command": Row(("bogus",), 2, "No such command 'bogus'"),
    "emulate --baud-drives 12345": Row(
        ("emulate", "--baud-drives", "12345"), 2, "bad --baud-drives 12345: the device runs at"
    ),
    # -- hangs and bounds
    "run --rate 1e9": Row(
        ("run", "--rate", "1e9", "--log", "{dir}/x.mcap"),
        2,
        "command line: [loop] rate_hz must be within 1..1000 Hz",
        no_log=True,
    ),
    "rate_hz = 1e308": Row(
        ("run", "--config", "{dir}/c.toml", "--log", "{dir}/x.mcap"),
        2,
        "c.toml: [loop] rate_hz must be within",
        _write("c.toml", "[loop]\nrate_hz = 1e308\n"),
        no_log=True,
    ),
    "run --duration 1e300": Row(
        ("run", "--duration", "1e300", "--log", "{dir}/x.mcap"),
        2,
        "duration_s must be positive, at most",
        no_log=True,
    ),
    "run --theta0 1e9": Row(
        (*RUN_SIM, "--theta0", "1e9", "--log", "{dir}/x.mcap"), 2, "bad --theta0", no_log=True
    ),
    "run --theta0 nan": Row(
        (*RUN_SIM, "--theta0", "nan", "--log", "{dir}/x.mcap"), 2, "bad --theta0", no_log=True
    ),
    "efficiency = 1e-300": Row(
        ("run", "--config", "{dir}/c.toml", "--log", "{dir}/x.mcap"),
        2,
        "[params] efficiency must be within 0.01..1",
        _write("c.toml", "[params]\nefficiency = 1e-300\n"),
        no_log=True,
    ),
    "efficiency asking beyond the drive": Row(
        ("run", "--config", "{dir}/c.toml", "--log", "{dir}/x.mcap"),
        2,
        "beyond the EPOS 24/5's 10 A",
        _write("c.toml", "[params]\nefficiency = 0.1\n"),
        no_log=True,
    ),
    "m = 1e300": Row(
        ("run", "--config", "{dir}/c.toml", "--print-config"),
        2,
        "[params] m must be positive, at most 1000 kg",
        _write("c.toml", "[params]\nm = 1e300\n"),
    ),
    "cycle_timeout_s = 1e300": Row(
        ("run", "--config", "{dir}/c.toml", "--print-config"),
        2,
        "cycle_timeout_s must be positive, at most 10 s",
        _write("c.toml", "[drives]\ncycle_timeout_s = 1e300\n"),
    ),
    "imu timeout_s = 1e300": Row(
        ("run", "--config", "{dir}/c.toml", "--print-config"),
        2,
        "[imu] timeout_s must be positive, at most 10 s",
        _write("c.toml", "[imu]\ntimeout_s = 1e300\n"),
    ),
    "gamma = 1e300": Row(
        ("run", "--config", "{dir}/c.toml", "--print-config"),
        2,
        "[weights] gamma must be positive",
        _write("c.toml", "[weights]\ngamma = 1e300\n"),
    ),
    "sim --rate 1e9": Row(
        ("sim", "--rate", "1e9", "--log", "{dir}/x.mcap"),
        2,
        "rate must be within 1..10000 Hz",
        no_log=True,
    ),
    "sim --duration 1e9": Row(
        ("sim", "--duration", "1e9", "--log", "{dir}/x.mcap"),
        2,
        "duration must be positive, at most 3600 s",
        no_log=True,
    ),
    "sim --theta0 nan": Row(
        ("sim", "--theta0", "nan", "--log", "{dir}/x.mcap"),
        2,
        "theta0 must lie within",
        no_log=True,
    ),
    "sim --push of 1e300 N m": Row(
        ("sim", "--push", "1:1e300:0.2", "--log", "{dir}/x.mcap"),
        2,
        "push torque must be within",
        no_log=True,
    ),
    "replay --start nan": Row(
        ("replay", "{log}", "--start", "nan"), 2, "--start must be a finite number"
    ),
    "replay --end inf": Row(
        ("replay", "{log}", "--end", "inf"), 2, "--end must be a finite number"
    ),
    "replay a FIFO": Row(
        ("replay", "{dir}/f.mcap"), 2, "a FIFO, not a regular file", _fifo("f.mcap"), timeout_s=10
    ),
    "replay --verify a FIFO": Row(
        ("replay", "--verify", "{dir}/f.mcap"),
        2,
        "a FIFO, not a regular file",
        _fifo("f.mcap"),
        timeout_s=20,
    ),
    "recover a FIFO": Row(
        ("recover", "{dir}/f.mcap.active"),
        2,
        "a FIFO, not a regular file",
        _fifo("f.mcap.active"),
        timeout_s=20,
    ),
    "replay /dev/zero": Row(
        ("replay", "{dir}/z.mcap"),
        2,
        "a device, not a regular file",
        _symlink_to_zero("z.mcap"),
        timeout_s=20,
    ),
    "replay --verify /dev/zero": Row(
        ("replay", "--verify", "{dir}/z.mcap"),
        2,
        "a device, not a regular file",
        _symlink_to_zero("z.mcap"),
        timeout_s=20,
    ),
    "recover /dev/zero": Row(
        ("recover", "{dir}/z.mcap.active"),
        2,
        "a device, not a regular file",
        _symlink_to_zero("z.mcap.active"),
        timeout_s=20,
    ),
    # -- config and spec files: regular files of a sane size and depth only
    "run --config /dev/zero": Row(
        ("run", "--config", "/dev/zero", "--print-config"),
        2,
        "cannot read /dev/zero: a device, not a regular file",
        timeout_s=20,
    ),
    "run --config a FIFO": Row(
        ("run", "--config", "{dir}/c.toml", "--log", "{dir}/x.mcap"),
        2,
        "a FIFO, not a regular file",
        _fifo("c.toml"),
        no_log=True,
        timeout_s=20,
    ),
    "sweep --spec a FIFO": Row(
        ("sweep", "--spec", "{dir}/s.toml"),
        2,
        "a FIFO, not a regular file",
        _fifo("s.toml"),
        timeout_s=20,
    ),
    "sweep --spec /dev/zero": Row(
        ("sweep", "--spec", "{dir}/s.toml"),
        2,
        "a device, not a regular file",
        _symlink_to_zero("s.toml"),
        timeout_s=20,
    ),
    "a config of 2 MiB": Row(
        ("run", "--config", "{dir}/c.toml", "--print-config"),
        2,
        "c.toml: larger than 1 MiB",
        _write("c.toml", "#" * (2 << 20)),
    ),
    "a config nested too deeply": Row(
        ("run", "--config", "{dir}/c.toml", "--print-config"),
        2,
        "c.toml: not valid TOML (arrays or tables nested too deeply)",
        _write("c.toml", "a = " + "[" * 100_000),
    ),
    "a spec nested too deeply": Row(
        ("sweep", "--spec", "{dir}/s.toml"),
        2,
        "s.toml: not valid TOML (arrays or tables nested too deeply)",
        _write("s.toml", "a = " + "{b = " * 100_000),
    ),
    "a spec not UTF-8": Row(
        ("sweep", "--spec", "{dir}/s.toml"),
        2,
        "s.toml: not UTF-8 text (byte 17)",
        _write("s.toml", "[set]\nrate_hz = '\xe9'\n".encode("latin-1")),
    ),
    # -- configuration files and the command line
    "non-UTF-8 TOML": Row(
        ("run", "--config", "{dir}/c.toml", "--print-config"),
        2,
        "not UTF-8 text",
        _write("c.toml", "[imu]\nport = '\xe9'\n".encode("latin-1")),
    ),
    "--rate 0 --print-config": Row(
        ("run", "--rate", "0", "--print-config"), 2, "twip-hil run: command line: [loop] rate_hz"
    ),
    "--port imu= twice": Row(
        ("run", "--port", "imu=/dev/a", "--port", "imu=/dev/b", "--print-config"),
        2,
        "--port imu= given twice",
    ),
    "missing --port": Row(
        ("run", *PORTS_MISSING, "--log", "{dir}/x.mcap"),
        2,
        "--port imu=/dev/nope-i: No such file or directory (serial ports here:",
        no_log=True,
    ),
    "non-tty --port": Row(
        (
            "run",
            "--port",
            "imu=/dev/null",
            "--port",
            "left=/dev/null",
            "--port",
            "right=/dev/null",
            "--log",
            "{dir}/x.mcap",
        ),
        2,
        "--port imu=/dev/null: not a serial device",
        no_log=True,
    ),
    # -- where the log goes
    "--log under a regular file": Row(
        (*RUN_SIM, "--log", "{dir}/file/x.mcap"), 2, "is not a directory", _write("file", "x")
    ),
    "--log ''": Row((*RUN_SIM, "--log", ""), 2, "the log needs a file name", no_log=True),
    "sim --log ''": Row(
        ("sim", "--duration", "0.2", "--log", ""), 2, "the log needs a file name", no_log=True
    ),
    "--log into a missing directory tree": Row(
        (*RUN_SIM, "--log", "{dir}/usb/logs/x.mcap"),
        2,
        "cannot create the log: no directory",
        absent=("usb",),
    ),
    "sim --log into a missing directory": Row(
        ("sim", "--duration", "0.2", "--log", "{dir}/usb/x.mcap"),
        2,
        "usb (create it first)",
        absent=("usb",),
    ),
    "--log in /proc": Row(
        (*RUN_SIM, "--log", "/proc/x.mcap"), 2, "cannot create the log /proc/x.mcap.active"
    ),
    "--log in a read-only directory": Row(
        (*RUN_SIM, "--log", "{dir}/ro/x.mcap"),
        2,
        "Permission denied",
        _read_only("ro"),
        unprivileged=True,
    ),
    "default logs/ in a read-only cwd": Row(
        RUN_SIM, 2, "cannot create the log directory logs", _read_only_cwd, unprivileged=True
    ),
    "sim default logs/ in a read-only cwd": Row(
        ("sim", "--duration", "0.2"),
        2,
        "cannot create the log directory logs",
        _read_only_cwd,
        unprivileged=True,
    ),
    "an existing NAME.mcap.active": Row(
        (*RUN_SIM, "--log", "{dir}/x.mcap"),
        2,
        "x.mcap.active exists: an unfinished log",
        _write("x.mcap.active", "x"),
    ),
    "an existing NAME.mcap": Row(
        (*RUN_SIM, "--log", "{dir}/x.mcap"),
        2,
        "x.mcap exists: give another --log",
        _write("x.mcap", "x"),
    ),
    "recover -o into a read-only directory": Row(
        ("recover", "{log}", "-o", "{dir}/ro/x.mcap"),
        2,
        "Permission denied",
        _read_only("ro"),
        unprivileged=True,
    ),
    "sim --plot into a missing directory": Row(
        ("sim", "--plot", "{dir}/nowhere/p.png"), 2, "no directory", no_log=True
    ),
    "sim --plot into a read-only directory": Row(
        ("sim", "--plot", "{dir}/ro/p.png"),
        2,
        "is not writable",
        _read_only("ro"),
        no_log=True,
        unprivileged=True,
    ),
    # -- a disk that fills up, a directory that goes, an output that cannot be written
    "disk full mid-sim": Row(
        ("sim", "--duration", "5", "--log", "{dir}/x.mcap"),
        1,
        "the log could not be written (File too large): x.mcap.active "
        "keeps at least the run up to t = ",
        file_limit=60_000,
    ),
    "disk full mid-run": Row(
        (*RUN_SIM[:-1], "3", "--log", "{dir}/x.mcap"),
        1,
        "the log could not be written (File too large)",
        file_limit=100_000,
        timeout_s=60,
    ),
    "log directory removed mid-run": Row(
        ("run", "--duration", "2.5", "--log", "{dir}/logs/x.mcap"),
        1,
        "the log could not be finished as",
        _write("logs/keep", ""),
        during=_remove_dir_once_logging("logs"),
        timeout_s=60,
    ),
    "stdout on /dev/full (print-config)": Row(
        ("run", "--print-config"),
        2,
        "cannot write the output: No space left on device",
        stdout="/dev/full",
    ),
    "stdout on /dev/full (replay)": Row(
        ("replay", "{log}"),
        2,
        "cannot write the output: No space left on device",
        stdout="/dev/full",
    ),
}


@pytest.fixture(scope="module")
def finished_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("finished") / "finished.mcap"
    out = subprocess.run(
        [*CLI, "sim", "--duration", "0.5", "--log", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    return path


def _preexec(row: Row) -> Callable[[], None] | None:
    if not (row.file_limit or (row.unprivileged and os.geteuid() == 0)):
        return None

    def before_exec() -> None:
        if row.file_limit:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past it fails, EFBIG
            resource.setrlimit(resource.RLIMIT_FSIZE, (row.file_limit, row.file_limit))
        if row.unprivileged and os.geteuid() == 0:  # root keeps its uid, loses the override
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            for capability in DAC_CAPABILITIES:
                if libc.prctl(PR_CAPBSET_DROP, capability, 0, 0, 0) != 0:
                    os._exit(125)

    return before_exec


@pytest.mark.parametrize("name", list(ROWS))
def test_bad_input_is_one_line_and_an_exit_status(name, tmp_path, finished_log):
    row = ROWS[name]
    directory = tmp_path / "row"
    directory.mkdir()
    row.setup(directory)
    args = [a.format(dir=directory, log=finished_log) for a in row.args]
    stdout = open(row.stdout, "w") if row.stdout else subprocess.PIPE  # noqa: SIM115
    proc = subprocess.Popen(
        [*CLI, *args],
        cwd=directory,
        stdout=stdout,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_preexec(row),
        env={**os.environ, **row.env},
    )
    if row.during is not None:
        row.during(directory)
    try:
        out, err = proc.communicate(timeout=row.timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail(f"{name}: still running after {row.timeout_s} s")
    finally:
        if row.stdout:
            stdout.close()
    assert "Traceback" not in err and "Traceback" not in (out or ""), err
    lines = err.splitlines()
    assert len(lines) == 1, f"{name}: {err!r}"
    assert row.needle in lines[0], lines[0]
    assert proc.returncode == row.code, (proc.returncode, err)
    if row.no_log:
        assert not (directory / "logs").exists() and not list(directory.glob("x.mcap*"))
    assert not [name for name in row.absent if os.path.lexists(directory / name)]


def test_printed_config_with_a_newline_in_a_port_path_reads_back(tmp_path):
    port = "imu=/dev/tty\nUSB0"
    args = ["run", "--port", port, "--port", 'drives=/dev/x\t"y"', "--print-config"]
    first = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=30)
    assert first.returncode == 0, first.stderr
    path = tmp_path / "c.toml"
    path.write_text(first.stdout)
    assert config.load(path).imu.port == "/dev/tty\nUSB0"
    again = subprocess.run(
        [*CLI, "run", "--config", str(path), "--print-config"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert again.returncode == 0 and again.stdout == first.stdout


def test_concurrent_runs_with_default_log_names_never_collide(tmp_path):
    procs = [
        subprocess.Popen(
            [*CLI, "sim", "--duration", "0.3", "--theta0", "5"],
            cwd=tmp_path,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(4)
    ]
    errors = [proc.communicate(timeout=60)[1] for proc in procs]
    assert [proc.returncode for proc in procs] == [0] * 4, errors
    logs = sorted((tmp_path / "logs").iterdir())
    assert len(logs) == 4 and all(p.suffix == ".mcap" for p in logs), logs


def test_a_dry_run_says_so_in_its_summary(tmp_path):
    out = subprocess.run(
        [*CLI, *RUN_SIM, "--dry-run", "--log", str(tmp_path / "d.mcap")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert "dry run:" in out.stdout and "no drive was enabled" in out.stdout
    as_json = subprocess.run(
        [*CLI, "replay", "--json", str(tmp_path / "d.mcap")], capture_output=True, text=True
    )
    assert json.loads(as_json.stdout)["dry_run"] is True
    replayed = subprocess.run(
        [*CLI, "replay", str(tmp_path / "d.mcap")], capture_output=True, text=True, timeout=60
    )
    assert "no drive was enabled" in replayed.stdout


def _plant_link_at_partial(out: Path) -> Path:
    """A symlink where the old code put its temporary file, pointing at a file of value."""
    victim = out.parent / "victim"
    victim.write_text("keep me")
    os.symlink(victim, out.with_name(out.name + ".partial"))
    return victim


def test_recover_never_writes_through_a_link_planted_at_a_temporary_name(tmp_path, finished_log):
    out = tmp_path / "out.mcap"
    victim = _plant_link_at_partial(out)
    done = subprocess.run(
        [*CLI, "recover", str(finished_log), "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    assert f"to {out} (nothing lost)" in done.stdout
    assert victim.read_text() == "keep me"
    replayed = subprocess.run(
        [*CLI, "replay", "--json", str(out)], capture_output=True, text=True, timeout=60
    )
    assert replayed.returncode == 0 and json.loads(replayed.stdout)["cycles"] > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mcap", "out.mcap.partial", "victim"]


def test_sweep_out_never_writes_through_a_link_planted_at_a_temporary_name(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    out = tmp_path / "out.parquet"
    victim = _plant_link_at_partial(out)
    args = [*CLI, "sweep", "--set", "theta0_deg=5", "--duration", "0.5", "--workers", "1"]
    first = subprocess.run(
        [*args, "--out", str(out), "--json"], capture_output=True, text=True, timeout=60
    )
    assert first.returncode == 0, first.stderr
    assert victim.read_text() == "keep me"
    assert pq.read_table(out).num_rows == 1
    resumed = subprocess.run(
        [*args, "--out", str(out), "--resume", "--json"], capture_output=True, text=True, timeout=60
    )
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads(resumed.stdout)["resumed"] == 1
    assert victim.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "out.parquet",
        "out.parquet.partial",
        "victim",
    ]
