"""The Python API to a log (open_log) and replay --csv --topic: the same columns and values."""

import csv

import numpy as np
import pytest
from conftest import twip_hil_cli

from twip_hil import open_log
from twip_hil.record.logread import LogError
from twip_hil.record.replay import csv_name
from twip_hil.sim import SimConfig, run_sim


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("api") / "sim.mcap"
    run_sim(SimConfig(theta0_deg=20.0, duration_s=1.0, scenario=None), path)
    return path


def test_open_log_lists_topics_metadata_and_summary(sim_log):
    log = open_log(sim_log)
    assert {"/control", "/loop", "/plant/truth"} <= set(log.topics)
    assert log.topics == sorted(log.topics)
    assert log.run["controller"] == "hinf" and log.run["rate_hz"] == 100.0
    assert log.summary["cycles"] == 100 == log.counts["/control"]
    assert log.notice is None


def test_a_table_has_t_s_then_each_field_dotted(sim_log):
    control = open_log(sim_log).table("/control")
    names = list(control)
    assert names[0] == "t_s" and "theta_rad" in names and "terms.KDsu" in names
    assert all(len(column) == 100 for column in control.values())
    assert control["t_s"].dtype == np.float64 and np.all(np.diff(control["t_s"]) > 0)
    assert control["theta_rad"][0] == pytest.approx(np.radians(20.0), abs=1e-9)
    assert control["controller"].dtype == object and control["controller"][0] == "hinf"


def test_a_table_holds_the_values_replay_csv_writes(sim_log, tmp_path, capsys):
    assert twip_hil_cli("replay", sim_log, "--csv", tmp_path, "--topic", "/control") == 0
    assert [p.name for p in tmp_path.iterdir()] == [csv_name("/control")]
    with (tmp_path / csv_name("/control")).open() as fh:
        rows = list(csv.DictReader(fh))
    table = open_log(sim_log).table("/control")
    assert list(rows[0]) == list(table)
    for name, column in table.items():
        if column.dtype == object:
            assert [row[name] for row in rows] == list(column)
        else:
            np.testing.assert_allclose([float(row[name]) for row in rows], column, rtol=1e-12)


def test_a_missing_topic_names_the_topics_there(sim_log, tmp_path, capsys):
    with pytest.raises(KeyError, match="/control"):
        open_log(sim_log).table("/imu")
    assert twip_hil_cli("replay", sim_log, "--csv", tmp_path, "--topic", "/imu") == 2
    err = capsys.readouterr().err
    assert "--topic /imu: not in this log" in err and "/control" in err
    assert not list(tmp_path.iterdir())
    assert twip_hil_cli("replay", sim_log, "--topic", "/control") == 2
    assert "give --csv DIR too" in capsys.readouterr().err


def test_to_pandas_is_the_table(sim_log):
    pd = pytest.importorskip("pandas")
    frame = open_log(sim_log).to_pandas("/loop")
    assert isinstance(frame, pd.DataFrame)
    assert list(frame.columns) == list(open_log(sim_log).table("/loop"))
    assert len(frame) == 100


def test_open_log_refuses_what_is_not_a_log(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not mcap at all")
    with pytest.raises(LogError):
        open_log(bad)


def test_replay_csv_topic_on_the_command_line(sim_log, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "csv"
    args = [sys.executable, "-m", "twip_hil", "replay", str(sim_log), "--csv", str(out)]
    done = subprocess.run(
        [*args, "--topic", "/loop", "--topic", "/control"], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert "csv: 2 files" in done.stdout
    assert sorted(p.name for p in out.iterdir()) == ["control.csv", "loop.csv"]
