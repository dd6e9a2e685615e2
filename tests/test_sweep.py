"""twip-hil sweep: specs and sampling, the boundary search, Parquet, resume, Dask, bad input."""

import contextlib
import gc
import http.server
import json
import math
import signal
import socket
import socketserver
import subprocess
import sys
import threading
import time

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from twip_hil.campaign import execute, inputs, scheduler
from twip_hil.campaign.engine import run_batch, sample_key
from twip_hil.campaign.spec import SpecError, SweepSpec, build, latin_hypercube, parse_axis
from twip_hil.campaign.store import COLUMNS
from twip_hil.campaign.sweep import MAX_BATCH, make_batches, run_sweep
from twip_hil.cli import app

runner = CliRunner()


def spec_of(*axes, duration_s=2.0, **kwargs):
    return build(
        None,
        axes=list(axes),
        settings=kwargs.pop("settings", []),
        random=kwargs.pop("random", None),
        seed=kwargs.pop("seed", None),
        duration_s=duration_s,
        boundary=kwargs.pop("boundary", None),
    )


def by_key(rows):
    return {sample_key(r): r for r in rows}


# -- specs and sampling ----------------------------------------------------------------------


def test_axes_parse_ranges_with_their_stop_and_lists_as_typed_values():
    assert parse_axis("theta0_deg=0:30:10").values == (0.0, 10.0, 20.0, 30.0)
    assert parse_axis("err_m=-0.2:0.2:0.1").values == (-0.2, -0.1, 0.0, 0.1, 0.2)
    assert parse_axis("theta0_deg=0:25:10").values == (0.0, 10.0, 20.0)
    assert parse_axis("controller=hinf,lqr").values == ("hinf", "lqr")
    assert parse_axis("quantize=on,off").values == (True, False)
    assert parse_axis("motor_torque_limit_Nm=2,4").values == (2.0, 4.0)


def test_a_grid_spans_every_combination_on_top_of_the_defaults_and_settings():
    spec = spec_of("err_m=-0.1,0.1", "controller=hinf,lqr", settings=["rate_hz=50"])
    points = spec.points()
    assert [(p["err_m"], p["controller"]) for p in points] == [
        (-0.1, "hinf"),
        (-0.1, "lqr"),
        (0.1, "hinf"),
        (0.1, "lqr"),
    ]
    assert all(p["rate_hz"] == 50.0 and p["theta0_deg"] == 76.0 for p in points)
    assert all(set(p) == set(inputs.INPUTS) | {"duration_s", "seed"} for p in points)


def test_latin_hypercube_puts_one_draw_in_each_stratum_and_deals_lists_evenly():
    axes = [parse_axis("theta0_deg=0:90:1"), parse_axis("controller=hinf,lqr")]
    n = 40
    drawn = latin_hypercube(axes, n, seed=3)
    strata = sorted(math.floor(d["theta0_deg"] / 90.0 * n) for d in drawn)
    assert strata == list(range(n))
    assert sum(d["controller"] == "hinf" for d in drawn) == n // 2
    assert drawn == latin_hypercube(axes, n, seed=3)
    assert drawn != latin_hypercube(axes, n, seed=4)


def test_batches_group_what_must_run_together_and_split_the_work():
    points = spec_of("controller=hinf,lqr", "theta0_deg=0:99:1").points()
    batches = make_batches(points, workers=2)
    assert sum(map(len, batches)) == len(points)
    for batch in batches:
        assert len({b["controller"] for b in batch}) == 1
    assert len(batches) == 2


def test_a_sample_gives_the_same_outcome_in_any_batch():
    points = spec_of("theta0_deg=10:70:20", settings=["gyro_noise=0.05", "delay_ms=5"]).points()
    together = run_batch(points)
    alone = [run_batch([p]) for p in points]
    for i, single in enumerate(alone):
        assert {k: v[0] for k, v in single.items()} == {k: v[i] for k, v in together.items()}


# -- the boundary ----------------------------------------------------------------------------


def test_the_boundary_is_the_largest_recoverable_theta0_to_a_tenth_of_a_degree():
    spec = spec_of("motor_torque_limit_Nm=1.5,2", boundary="theta0_deg", duration_s=4.0)
    result = run_sweep(spec, workers=1)
    assert [b["motor_torque_limit_Nm"] for b in result.boundary] == [1.5, 2.0]
    for point, found in zip(spec.points(), result.boundary, strict=True):
        edge = found["theta0_deg"]
        assert 10.0 < edge < 99.0
        check = run_batch([{**point, "theta0_deg": edge}, {**point, "theta0_deg": edge + 0.1}])
        assert check["recovered"] == [True, False]
    assert result.boundary[0]["theta0_deg"] < result.boundary[1]["theta0_deg"]
    assert result.summary()["samples"] == len(result.rows) == 2 * (100 + 9)  # two rounds


def test_json_summary_keeps_the_contract():
    out = runner.invoke(
        app,
        [
            "sweep",
            "--boundary",
            "theta0_deg",
            "--axis",
            "motor_torque_limit_Nm=4",
            "--duration",
            "6",
            "--workers",
            "1",
            "--json",
        ],
    )
    assert out.exit_code == 0, out.stderr
    summary = json.loads(out.stdout)
    assert set(summary) == {
        "samples",
        "recovered",
        "wall_s",
        "robot_s_per_s",
        "workers",
        "resumed",
        "boundary",
    }
    assert summary["workers"] == 1 and summary["samples"] == 100 + 9
    (point,) = summary["boundary"]
    assert point["motor_torque_limit_Nm"] == 4.0 and 90.0 < point["theta0_deg"] < 100.0


# -- Parquet, resume, a kill -----------------------------------------------------------------


def test_parquet_holds_a_row_per_sample_and_resume_runs_only_the_rest(tmp_path):
    out = tmp_path / "sweep.parquet"
    first = run_sweep(spec_of("theta0_deg=0:60:20", "err_m=0,0.2"), out=out, workers=1)
    table = pq.read_table(out)
    assert tuple(table.column_names) == COLUMNS and table.num_rows == 8
    assert first.resumed == 0

    wider = spec_of("theta0_deg=0:80:20", "err_m=0,0.2")
    second = run_sweep(wider, out=out, resume=True, workers=1)
    assert second.resumed == 8 and len(second.rows) == 10
    assert pq.read_table(out).num_rows == 10
    fresh = run_sweep(wider, workers=1)
    assert by_key(second.rows) == by_key(fresh.rows)


def test_a_killed_sweep_leaves_a_readable_file_that_resume_completes(tmp_path):
    out = tmp_path / "killed.parquet"
    args = ["--axis", "theta0_deg=0:60:0.01", "--duration", "2", "--workers", "1", "--out",
            str(out)]  # fmt: skip
    total = len(spec_of("theta0_deg=0:60:0.01").points())
    proc = subprocess.Popen(
        [sys.executable, "-m", "twip_hil", "sweep", *args, "--json"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 30.0
    while not out.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
    rows = pq.read_table(out).num_rows
    assert 0 < rows < total and rows % MAX_BATCH == 0  # whole batches only

    done = runner.invoke(app, ["sweep", *args, "--resume", "--json"])
    assert done.exit_code == 0, done.stderr
    assert json.loads(done.stdout)["resumed"] == rows
    table = pq.read_table(out)
    assert table.num_rows == total
    assert len({sample_key(r) for r in table.to_pylist()}) == total


# -- Dask ------------------------------------------------------------------------------------


def test_a_dask_cluster_gives_the_local_results_sample_by_sample():
    distributed = pytest.importorskip("distributed")
    spec = spec_of(
        "theta0_deg=0:90:15",
        "controller=hinf,lqr",
        "err_l=-0.2,0.2",
        settings=["gyro_noise=0.02", "push_Nm=6", "push_t_s=1"],
    )
    local = run_sweep(spec, workers=1)
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        remote = run_sweep(spec, scheduler=cluster.scheduler_address)
        worker = next(iter(cluster.scheduler_info["workers"]))
        with pytest.raises(
            scheduler.SchedulerError, match="is a Dask Worker, not a Dask scheduler"
        ):
            run_sweep(spec, scheduler=worker)
    assert remote.workers == 2
    assert len(remote.rows) == len(local.rows) == 28
    assert by_key(remote.rows) == by_key(local.rows)
    assert 0 < sum(r["recovered"] for r in local.rows) < 28


# -- plot ------------------------------------------------------------------------------------


def test_plot_draws_the_workspace_map(tmp_path):
    png = tmp_path / "map.png"
    out = runner.invoke(
        app,
        ["sweep", "--axis", "theta0_deg=0:90:30", "--axis", "motor_torque_limit_Nm=1,3",
         "--axis", "controller=hinf,lqr", "--duration", "2", "--workers", "1", "--plot", str(png)],
    )  # fmt: skip
    assert out.exit_code == 0, out.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--axis", "thetta0=0:10:1"], "unknown input 'thetta0'"),
        (["--axis", "theta0_deg=10:0:1"], "empty range"),
        (["--axis", "theta0_deg=0:10:0"], "empty range"),
        (["--axis", "theta0_deg=0:120:10"], "out of range"),
        (["--axis", "theta0_deg"], "expected NAME=START:STOP:STEP"),
        (["--axis", "controller=hinf,pid"], "unknown controller 'pid'"),
        (["--set", "err_m=heavy"], "expected a number"),
        (["--set", "wus=6"], "gamma must exceed"),
        (["--boundary", "phi_dot0"], "unknown boundary"),
        (["--boundary", "theta0_deg", "--axis", "theta0_deg=0,10"], "cannot be an axis"),
        (["--random", "10"], "give at least one --axis"),
        (["--duration", "0"], "duration must be"),
        (["--duration", "1e9"], "duration must be positive, at most 3600 s"),
        (["--axis", "rate_hz=1e9"], "rate_hz=1000000000.0: out of range (within 1..10000 Hz)"),
        (["--set", "push_Nm=1e300"], "out of range (within -1000..1000 N m)"),
        (["--set", "phi_dot_ref=1e9"], "out of range (within -50..50 rad/s)"),
        (["--set", "err_m=1e300"], "m = 3.75 x (1 + error) positive, at most 1000 kg"),
        (["--axis", "theta0_deg=1:2:1e-12"], "1,000,000,000,001 values, more than the 1,000,000"),
        (
            [
                "--axis",
                "theta0_deg=0:99:0.01",
                "--axis",
                "err_m=0:1:0.01",
                "--axis",
                "controller=hinf,lqr",
            ],
            "the axes span 2,000,002 samples, more than the 1,000,000",
        ),
        (["--random", "1000001", "--axis", "theta0_deg=0:10:1"], "--random takes 1..1,000,000"),
        (["--seed", "-1"], "--seed must be within 0..2**63-1"),
        (["--resume"], "--resume needs the --out"),
        (["--workers", "0"], "--workers must be within 1.."),
        (["--workers", "100000"], "--workers must be within 1.."),
        (["--plot", "map.png"], "--plot maps theta0_deg"),
        (["--spec", "missing.toml"], "cannot read missing.toml"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, words):
    out = runner.invoke(app, ["sweep", "--duration", "1", "--workers", "1", *args])
    assert out.exit_code == 2
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith("twip-hil sweep: ") and words in line


@pytest.mark.parametrize(
    ("name", "sim_field", "inside", "beyond"),
    [
        ("rate_hz", "rate_hz", 10_000.0, 10_000.5),
        ("phi_dot_ref", "phi_dot_ref_rad_s", -50.0, -50.5),
        ("theta0_deg", "theta0_deg", 99.9, 100.0),
    ],
)
def test_a_sample_takes_the_values_sim_takes_and_refuses_the_others(
    name, sim_field, inside, beyond
):
    from twip_hil.sim import SimConfig

    short = {"duration_s": 0.01}
    assert inputs.checked(name, inside) == inside
    SimConfig(**short, **{sim_field: inside})
    with pytest.raises(ValueError, match="out of range"):
        inputs.checked(name, beyond)
    with pytest.raises(ValueError, match="must"):
        SimConfig(**short, **{sim_field: beyond})


def test_the_duration_and_push_ranges_are_sims():
    from twip_hil.sim import Push, SimConfig

    spec_of(duration_s=3600.0)
    SimConfig(duration_s=3600.0)
    with pytest.raises(SpecError, match="at most 3600 s"):
        spec_of(duration_s=3600.5)
    with pytest.raises(ValueError, match="at most 3600 s"):
        SimConfig(duration_s=3600.5)
    assert inputs.checked("push_Nm", -1000.0) == Push(0.0, -1000.0, 0.2).torque_Nm
    with pytest.raises(ValueError, match="out of range"):
        inputs.checked("push_Nm", 1000.5)
    with pytest.raises(ValueError, match="push torque must be within"):
        Push(0.0, 1000.5, 0.2)


def test_an_existing_out_file_needs_resume(tmp_path):
    out = tmp_path / "x.parquet"
    out.write_bytes(b"not parquet")
    first = runner.invoke(app, ["sweep", "--duration", "1", "--out", str(out)])
    assert first.exit_code == 2 and "--resume" in first.stderr
    second = runner.invoke(app, ["sweep", "--duration", "1", "--out", str(out), "--resume"])
    assert second.exit_code == 2 and "not a readable Parquet file" in second.stderr


def test_the_worker_count_is_capped_at_four_per_core():
    most = 4 * execute.cpu_count()
    assert execute.check(most, None) is None
    with pytest.raises(execute.ExecutorError, match=f"within 1..{most} "):
        execute.check(most + 1, None)


@pytest.mark.parametrize(
    ("address", "normal"),
    [
        ("tcp://127.0.0.1:8786", "tcp://127.0.0.1:8786"),
        ("127.0.0.1:8786", "tcp://127.0.0.1:8786"),
        ("tls://sched.example:08786", "tls://sched.example:8786"),
        ("[::1]:8786", "tcp://[::1]:8786"),
    ],
)
def test_scheduler_addresses_take_tcp_tls_or_host_port(address, normal):
    assert scheduler.normalize(address) == normal


@pytest.mark.parametrize(
    "address",
    ["garbage", "tcp://127.0.0.1", "udp://127.0.0.1:8786", "127.0.0.1:99999", "inproc://x", ""],
)
def test_a_malformed_scheduler_address_is_one_line_before_any_connection(address):
    out = runner.invoke(app, ["sweep", "--duration", "1", "--scheduler", address])
    assert out.exit_code == 2
    (line,) = out.stderr.strip().splitlines()
    assert "expected tcp://HOST:PORT, tls://HOST:PORT or HOST:PORT" in line


def test_tls_without_a_certificate_is_one_line():
    out = runner.invoke(app, ["sweep", "--duration", "1", "--scheduler", "tls://127.0.0.1:8786"])
    assert out.exit_code == 2
    (line,) = out.stderr.strip().splitlines()
    assert "tls:// needs the client's certificate" in line


class _Silent(socketserver.BaseRequestHandler):
    """Accepts, then waits for a request line that never comes (an HTTP server's part)."""

    def handle(self):
        with contextlib.suppress(OSError):
            self.request.recv(1 << 16)
            self.request.recv(1 << 16)


class _Garbage(socketserver.BaseRequestHandler):
    """Answers anything with bytes that are not Dask's protocol."""

    def handle(self):
        with contextlib.suppress(OSError):
            self.request.sendall(b"HTTP/1.0 400 Bad request\r\n\r\n" + b"\xff" * 64)
            self.request.recv(1 << 16)


class _Http(http.server.SimpleHTTPRequestHandler):
    """An HTTP server's handler, quiet: it logs on the test's stderr otherwise."""

    def log_message(self, *args):
        pass


@contextlib.contextmanager
def serving(handler):
    """``handler`` on a loopback port, in a thread: its address."""
    server = socketserver.ThreadingTCPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"tcp://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def _unused_port():
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("handler", "words"),
    [
        (None, "no Dask scheduler answered within 1 s"),  # refused
        (_Silent, "no Dask scheduler answered within 1 s"),
        (_Http, "Dask scheduler"),  # waits for a line end, or answers 400
        (_Garbage, "is not a Dask scheduler (its answer is not Dask's protocol)"),
    ],
)
def test_a_peer_that_is_not_a_scheduler_is_one_line_and_leaves_nothing_behind(
    monkeypatch, handler, words
):
    pytest.importorskip("distributed")
    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    monkeypatch.setattr(scheduler, "CONNECT_TIMEOUT_S", 1.0)
    with contextlib.ExitStack() as stack:
        if handler is None:
            address = f"tcp://127.0.0.1:{_unused_port()}"
        else:
            address = stack.enter_context(serving(handler))
        out = runner.invoke(app, ["sweep", "--duration", "1", "--scheduler", address])
    assert out.exit_code == 2, out.stderr
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith(f"twip-hil sweep: --scheduler {address}: ") and words in line
    gc.collect()  # a half-made Client would complain here, closing itself
    assert unraisable == []


def test_an_interrupt_before_the_first_batch_says_nothing_was_written(tmp_path, monkeypatch):
    def interrupted(batch):
        raise KeyboardInterrupt

    monkeypatch.setattr(execute, "run_batch", interrupted)
    out_path = tmp_path / "never.parquet"
    args = ["sweep", "--duration", "1", "--workers", "1", "--out", str(out_path), "--json"]
    out = runner.invoke(app, args)
    assert out.exit_code == 1
    (line,) = out.stderr.strip().splitlines()
    assert (
        line
        == f"twip-hil sweep: interrupted; nothing was written to {out_path} (no batch had finished)"
    )
    assert not out_path.exists()


def test_an_interrupt_after_a_batch_says_the_file_holds_it(tmp_path, monkeypatch):
    calls = []

    def second_interrupted(batch):
        calls.append(batch)
        if len(calls) > 1:
            raise KeyboardInterrupt
        return run_batch(batch)

    monkeypatch.setattr(execute, "run_batch", second_interrupted)
    out_path = tmp_path / "half.parquet"
    args = ["sweep", "--axis", "controller=hinf,lqr", "--duration", "1", "--workers", "1",
            "--out", str(out_path), "--json"]  # fmt: skip
    out = runner.invoke(app, args)
    assert out.exit_code == 1
    (line,) = out.stderr.strip().splitlines()
    assert line.endswith(f"interrupted; {out_path} holds the finished batches (--resume continues)")
    assert pq.read_table(out_path).num_rows == 1


def test_a_spec_file_is_the_command_line_in_toml(tmp_path):
    path = tmp_path / "spec.toml"
    path.write_text(
        'duration = 2.0\nboundary = "theta0_deg"\n[set]\nrate_hz = 50\n'
        '[axes]\nmotor_torque_limit_Nm = [2, 4]\nerr_m = "-0.2:0.2:0.2"\n'
    )
    spec = build(path, axes=["err_m=0"], settings=[], random=None, seed=None,
                 duration_s=None, boundary=None)  # fmt: skip
    assert spec.duration_s == 2.0 and spec.boundary == "theta0_deg"
    assert [(a.name, a.values) for a in spec.axes] == [
        ("motor_torque_limit_Nm", (2.0, 4.0)),
        ("err_m", (0.0,)),
    ]
    assert spec.points()[0]["rate_hz"] == 50.0
    path.write_text("[axes]\nfoo = [1]\n")
    with pytest.raises(SpecError, match="unknown input 'foo'"):
        build(path, axes=[], settings=[], random=None, seed=None, duration_s=None, boundary=None)
    assert SweepSpec().base()["seed"] == 0
