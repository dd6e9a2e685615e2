"""A user's own controller through sim and replay: by file, module and entry point, with
options, faults, and verification against the code that ran."""

import importlib.metadata
import json
import subprocess
import sys
import textwrap

import pytest

from twip_hil import open_log
from twip_hil.control import loading

CLI = [sys.executable, "-m", "twip_hil"]

PD = textwrap.dedent(
    """
    class PD:
        name = "pd"

        def __init__(self, params, rate_hz, kp=60.0, kd=8.0, kw=0.5):
            self.kp, self.kd, self.kw = kp, kd, kw

        def torque(self, theta, theta_dot, phi_dot, phi_dot_ref=0.0):
            return self.kp * theta + self.kd * theta_dot + self.kw * (phi_dot - phi_dot_ref)
    """
)


def cli(*args, cwd=None):
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, cwd=cwd)


@pytest.fixture
def pd_file(tmp_path):
    path = tmp_path / "pd.py"
    path.write_text(PD)
    return path


def test_a_pd_from_a_file_balances_in_sim_and_verifies(pd_file, tmp_path):
    log = tmp_path / "pd.mcap"
    done = cli("sim", "--theta0", 20, "--duration", 4, "--controller", f"{pd_file}:PD",
               "--log", log, "--json")  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["settling_time_s"] is not None and abs(summary["theta_deg"]["final"]) < 2
    run = open_log(log).run
    assert run["controller"] == f"{pd_file}:PD"
    assert run["controller_source"]["sha256"] == loading.source_sha256(pd_file)
    verified = cli("replay", log, "--verify")
    assert verified.returncode == 0, verified.stderr
    assert "400 torques recomputed bit for bit (pd)" in verified.stdout


def test_verify_refuses_a_controller_whose_file_changed(pd_file, tmp_path):
    log = tmp_path / "pd.mcap"
    assert cli("sim", "--theta0", 20, "--duration", 1, "--controller", f"{pd_file}:PD",
               "--log", log).returncode == 0  # fmt: skip
    pd_file.write_text(PD.replace("kp=60.0", "kp=61.0"))
    done = cli("replay", log, "--verify")
    assert done.returncode == 2
    (line,) = done.stderr.strip().splitlines()
    assert f"controller {pd_file}:PD: its sha256 was" in line and "code that ran" in line
    pd_file.unlink()
    gone = cli("replay", log, "--verify")
    assert gone.returncode == 2 and "cannot re-run the controller that ran" in gone.stderr


def test_a_relative_file_spec_verifies_from_another_directory(pd_file, tmp_path):
    log = tmp_path / "pd.mcap"
    done = cli("sim", "--duration", 1, "--theta0", 10, "--controller", "pd.py:PD",
               "--log", log, cwd=pd_file.parent)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert cli("replay", log, "--verify", cwd="/").returncode == 0


def test_options_from_the_command_line_reach_the_controller_and_the_log(pd_file, tmp_path):
    log = tmp_path / "pd.mcap"
    done = cli("sim", "--theta0", 20, "--duration", 3, "--controller", f"{pd_file}:PD",
               "--controller-opt", "kp=-1", "--controller-opt", "kd=0", "--log", log)  # fmt: skip
    assert done.returncode == 1 and "the robot fell" in done.stderr  # kp < 0 cannot balance
    assert open_log(log).run["controller_options"] == {"kp": -1, "kd": 0}
    assert cli("replay", log, "--verify").returncode == 0  # verified with its options


def test_a_module_spec_runs_in_sim(tmp_path):
    import os

    (tmp_path / "lab_pd.py").write_text(PD)
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    args = ["sim", "--duration", "1", "--theta0", "10", "--controller", "lab_pd:PD"]
    done = subprocess.run(
        [*CLI, *args, "--log", str(tmp_path / "m.mcap")], capture_output=True, text=True, env=env
    )
    assert done.returncode == 0, done.stderr
    assert open_log(tmp_path / "m.mcap").run["controller_source"]["target"] == "lab_pd:PD"


def fake_entry_point(monkeypatch, name: str, target: str) -> None:
    """``name`` registered in the controllers' entry-point group, as an installed package
    would: the lookup faked at its boundary, importlib.metadata."""
    entry = importlib.metadata.EntryPoint(name, target, loading.ENTRY_POINT_GROUP)
    real = importlib.metadata.entry_points

    def entry_points(**select):
        if select.get("group") == loading.ENTRY_POINT_GROUP and select.get("name") == name:
            return importlib.metadata.EntryPoints([entry])
        return real(**select)

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)


def test_an_entry_point_runs_in_sim(pd_file, tmp_path, monkeypatch):
    """The lookup faked at its boundary: importlib.metadata's entry points."""
    from twip_hil.sim import SimConfig, run_sim

    monkeypatch.syspath_prepend(str(pd_file.parent))
    fake_entry_point(monkeypatch, "labpd", "pd:PD")
    config = SimConfig(theta0_deg=10.0, duration_s=1.0, scenario=None, controller="labpd")
    trace, path = run_sim(config, tmp_path / "ep.mcap")
    assert trace.fault is None
    assert open_log(path).run["controller_source"]["target"] == "pd:PD"
    sys.modules.pop("pd", None)


@pytest.mark.parametrize(
    ("body", "says"),
    [
        ("raise ZeroDivisionError('gain / 0')", "controller pd raised ZeroDivisionError: gain / 0"),
        ("return float('nan')", "controller pd returned a torque of nan"),
    ],
)
def test_a_controller_that_raises_or_returns_nan_ends_sim_as_a_fault(tmp_path, body, says):
    path = tmp_path / "bad.py"
    path.write_text(PD.replace("return self.kp * theta", f"{body}  #"))
    log = tmp_path / "bad.mcap"
    done = cli("sim", "--duration", 1, "--controller", f"{path}:PD", "--log", log)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [f"twip-hil sim: fault at t = 0.00 s: {says}"]
    assert "Traceback" not in done.stderr
    events = open_log(log).table("/events")
    if "raise" in body:
        assert any("Traceback" in m and "ZeroDivisionError" in m for m in events["message"])


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--controller", "{dir}/missing.py:PD"], "No such file"),
        (["--controller", "{dir}/pd.py:Nope"], "has no attribute 'Nope'"),
        (["--controller", "{dir}/pd.py:PD", "--controller-opt", "kq=1"], "bad options"),
        (["--controller", "{dir}/pd.py:PD", "--controller-opt", "kp"], "expected KEY=VALUE"),
    ],
)
def test_a_bad_controller_is_bad_usage_and_makes_no_log(pd_file, tmp_path, args, says):
    log = tmp_path / "never.mcap"
    done = cli("sim", *(a.format(dir=tmp_path) for a in args), "--log", log)
    assert done.returncode == 2
    (line,) = done.stderr.strip().splitlines()
    assert says in line
    assert not log.exists()


def test_a_sweep_runs_a_file_controller_beside_hinf(pd_file, tmp_path):
    out = tmp_path / "s.parquet"
    done = cli("sweep", "--axis", f"controller=hinf,{pd_file}:PD", "--axis",
               "theta0_deg=10:30:10", "--duration", 2, "--workers", 2, "--out", out,
               "--json")  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["samples"] == 6
    pq = pytest.importorskip("pyarrow.parquet")
    rows = pq.read_table(out).to_pylist()
    assert sorted({r["controller"] for r in rows}) == sorted({"hinf", f"{pd_file}:PD"})
    assert all(r["recovered"] for r in rows)


def test_a_sweep_sample_whose_controller_raises_falls_and_the_rest_run(tmp_path):
    from twip_hil.campaign.engine import run_batch
    from twip_hil.campaign.inputs import defaults

    path = tmp_path / "flaky.py"
    raising = "if theta > 0.5:\n            raise ValueError\n        return self.kp"
    path.write_text(PD.replace("return self.kp", raising))
    samples = [{**defaults(), "controller": f"{path}:PD", "theta0_deg": t, "duration_s": 2.0,
                "seed": 0} for t in (10.0, 40.0)]  # fmt: skip
    outcome = run_batch(samples)
    assert outcome["recovered"] == [True, False]
    assert outcome["fell_at_s"][0] is None and outcome["fell_at_s"][1] is not None


def test_a_sweep_with_a_controller_that_does_not_build_is_bad_usage(tmp_path):
    done = cli("sweep", "--set", f"controller={tmp_path}/none.py:PD", "--duration", 1)
    assert done.returncode == 2
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith(f"twip-hil sweep: controller {tmp_path}/none.py:PD: cannot read")


VECTOR_PD = PD + textwrap.dedent(
    """

    class VectorPD(PD):
        name = "vector-pd"
        batch_calls = 0

        def torque_batch(self, theta, theta_dot, phi_dot, phi_dot_ref):
            VectorPD.batch_calls += 1
            return self.kp * theta + self.kd * theta_dot + self.kw * (phi_dot - phi_dot_ref)
    """
)


def test_a_vectorized_form_runs_once_for_the_batch_with_the_scalar_outcomes(tmp_path):
    from twip_hil.campaign.engine import run_batch
    from twip_hil.campaign.inputs import defaults

    path = tmp_path / "vpd.py"
    path.write_text(VECTOR_PD)

    def samples(attr):
        return [{**defaults(), "controller": f"{path}:{attr}", "theta0_deg": t,
                 "duration_s": 2.0, "seed": 0} for t in (10.0, 30.0, 50.0)]  # fmt: skip

    vectorized, scalar = run_batch(samples("VectorPD")), run_batch(samples("PD"))
    assert vectorized == scalar  # the same arithmetic, on arrays or one sample at a time
    module = next(m for n, m in sys.modules.items() if n.startswith("twip_hil_user.vpd_"))
    assert module.VectorPD.batch_calls == 200  # one call a cycle for the three samples


def test_a_module_and_an_entry_point_run_against_the_emulated_robot_and_in_a_sweep(
    tmp_path, monkeypatch
):
    """The entry-point lookup faked at its boundary (importlib.metadata), in this process:
    run on the simulated clock (twip_hil.testing) and the sweep's batch engine."""
    from twip_hil.campaign.engine import check_controllers, run_batch
    from twip_hil.campaign.inputs import defaults
    from twip_hil.testing import run_emulated

    (tmp_path / "lab_pd2.py").write_text(PD)
    monkeypatch.syspath_prepend(str(tmp_path))
    fake_entry_point(monkeypatch, "labpd2", "lab_pd2:PD")
    for spec in ("lab_pd2:PD", "labpd2"):
        result = run_emulated(spec, theta0_deg=15, duration_s=2, log_path=tmp_path / f"{spec}.mcap")
        assert result.exit_code == 0, result.reason
        assert abs(result.summary["theta_deg"]["final"]) < 2
        assert open_log(result.log_path).run["controller_source"]["target"] == "lab_pd2:PD"
        check_controllers({spec}, {100.0})
        sample = {**defaults(), "controller": spec, "theta0_deg": 15.0, "duration_s": 2.0,
                  "seed": 0}  # fmt: skip
        assert run_batch([sample])["recovered"] == [True]
    sys.modules.pop("lab_pd2", None)
