import dataclasses
import json
import math
import re
import struct
import sys

import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from twip_hil import plot
from twip_hil.cli import app
from twip_hil.control.controller import HInfController, LqrController
from twip_hil.control.model import TwipParams
from twip_hil.plot import PlotUnavailable, check_target, plot_panels, push_mark
from twip_hil.record.messages import event_category
from twip_hil.sim import (
    FIG4_PUSH_NM,
    SCENARIOS,
    Push,
    SimConfig,
    parse_push,
    run_sim,
    simulate,
)

P = TwipParams()
BAND_RAD = math.radians(2.0)


def settling_time_s(trace) -> float | None:
    """The first time after which |theta| stays below 2 degrees."""
    outside = [t for t, th in zip(trace.t_s, trace.theta_rad, strict=True) if abs(th) >= BAND_RAD]
    if not outside:
        return 0.0
    last = trace.t_s.index(outside[-1])
    return trace.t_s[last + 1] if last + 1 < len(trace.t_s) else None


@pytest.fixture(scope="module")
def fig3():
    return simulate(P, HInfController(P), SCENARIOS["fig3"])


@pytest.fixture(scope="module")
def fig4():
    return simulate(P, HInfController(P), SCENARIOS["fig4"])


def test_fig3_settles_within_5_s_under_the_limit(fig3):
    assert fig3.fault is None
    assert fig3.t_s[-1] == pytest.approx(9.99)
    assert math.degrees(fig3.theta_rad[0]) == pytest.approx(76.0)
    t_settle = settling_time_s(fig3)
    assert t_settle is not None and 2.0 < t_settle < 5.0
    assert max(map(abs, fig3.tau_Nm)) == pytest.approx(P.pair_torque_limit_Nm)
    assert max(map(abs, fig3.tau_asked_Nm)) > 5 * P.pair_torque_limit_Nm  # the limit is active
    assert abs(fig3.phi_dot_rad_s[-1]) < 0.05
    assert abs(fig3.phi_dot_rad_s[-1]) < 0.2 * abs(fig3.phi_dot_rad_s[fig3.t_s.index(5.0)])


@pytest.mark.parametrize("theta0_deg", [90.0, -90.0, -76.0])
def test_settles_from_the_horizontal_too(theta0_deg):
    trace = simulate(P, HInfController(P), SimConfig(theta0_deg=theta0_deg))
    assert trace.fault is None
    t_settle = settling_time_s(trace)
    assert t_settle is not None and t_settle < 5.0
    assert abs(trace.phi_dot_rad_s[-1]) < 0.05


def test_fig4_rejects_every_push_near_48_degrees(fig4):
    assert fig4.fault is None
    pushes = SCENARIOS["fig4"].pushes
    assert [p.torque_Nm for p in pushes] == [FIG4_PUSH_NM * s for s in (1, -1, 1, -1, 1, -1)]
    assert [p.start_s for p in pushes] == [5.0, 10.0, 15.0, 20.0, 25.0, 30.0]
    for push in pushes:
        window = [
            (t, th)
            for t, th in zip(fig4.t_s, fig4.theta_rad, strict=True)
            if push.start_s <= t < push.start_s + 5.0
        ]
        tilt_deg = max(abs(math.degrees(th)) for _, th in window)
        assert 44.0 < tilt_deg < 52.0
        worst = min(window, key=lambda w: -abs(w[1]))
        assert math.copysign(1, worst[1]) == -math.copysign(1, push.torque_Nm)
        assert abs(window[-1][1]) < BAND_RAD  # back upright before the next push
    assert settling_time_s(fig4) < 35.0
    assert abs(fig4.phi_dot_rad_s[-1]) < 0.05
    pushed = [t for t, tp in zip(fig4.t_s, fig4.tau_push_Nm, strict=True) if tp]
    assert len(pushed) == 6 * 20  # 0.2 s at 100 Hz, six times


def test_lqr_balances_from_a_small_angle():
    trace = simulate(P, LqrController(P), SimConfig(theta0_deg=10.0, controller="lqr"))
    assert trace.fault is None
    assert settling_time_s(trace) < 1.0
    assert abs(trace.phi_dot_rad_s[-1]) < 0.05


def test_wheel_speed_follows_its_reference():
    trace = simulate(
        P, HInfController(P), SimConfig(theta0_deg=5.0, duration_s=20.0, phi_dot_ref_rad_s=1.0)
    )
    assert trace.phi_dot_rad_s[-1] == pytest.approx(1.0, abs=1e-3)
    assert abs(trace.theta_rad[-1]) < 1e-3


def test_a_weak_actuator_lets_it_fall_and_the_run_ends():
    weak = dataclasses.replace(P, motor_torque_limit_Nm=1.0)
    trace = simulate(weak, HInfController(weak), SimConfig(theta0_deg=30.0))
    assert trace.fault == "tilt beyond 100 degrees: the robot fell"
    assert trace.fault_t_s == pytest.approx(trace.t_s[-1] + 0.01)
    assert trace.fault_t_s < 5.0


def test_zero_order_hold_at_the_control_rate():
    config = SimConfig(theta0_deg=10.0, duration_s=1.0, rate_hz=30.0)
    trace = simulate(P, HInfController(P), config)
    assert len(trace.t_s) == 30
    assert trace.t_s[1] == pytest.approx(1 / 30)
    fast = simulate(P, HInfController(P), dataclasses.replace(config, rate_hz=400.0))
    assert len(fast.t_s) == 400
    assert settling_time_s(trace) is not None and settling_time_s(fast) is not None


def test_simulation_is_deterministic():
    config = SimConfig(theta0_deg=20.0, duration_s=2.0, pushes=(Push(0.5, 3.0, 0.1),))
    first = simulate(P, HInfController(P), config)
    second = simulate(P, HInfController(P), config)
    assert first == second


@pytest.mark.parametrize(
    ("text", "push"),
    [("5:10.3:0.2", Push(5.0, 10.3, 0.2)), ("0:-2:1e-1", Push(0.0, -2.0, 0.1))],
)
def test_parse_push(text, push):
    assert parse_push(text) == push


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("5:10", "expected T:TORQUE:DURATION"),
        ("5:ten:0.2", "must be numbers"),
        ("-1:2:0.2", "start must be a time"),
        ("1:2:0", "duration must be positive"),
        ("1:nan:0.2", "torque must be within"),
        ("1:1e300:0.2", "torque must be within"),
        ("", "expected T:TORQUE:DURATION"),
    ],
)
def test_parse_push_rejects_garbage(text, message):
    with pytest.raises(ValueError, match=message):
        parse_push(text)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"rate_hz": 0.0}, "rate must be"),
        ({"rate_hz": 1e9}, "rate must be within 1..10000 Hz"),
        ({"duration_s": 1e9}, "duration must be positive, at most 3600 s"),
        ({"theta0_deg": math.nan}, "theta0 must lie within"),
        ({"duration_s": -1.0}, "duration must be"),
        ({"duration_s": 0.001}, "shorter than one control period"),
        ({"theta0_deg": 120.0}, "theta0 must lie within"),
        ({"controller": " "}, "controller must be a SPEC"),
        ({"phi_dot_ref_rad_s": math.inf}, "phi_dot_ref must be"),
    ],
)
def test_sim_config_is_validated(change, message):
    with pytest.raises(ValueError, match=message):
        SimConfig(**change)


def test_run_sim_records_the_contract_topics(tmp_path):
    config = dataclasses.replace(SCENARIOS["fig4"], duration_s=12.0)
    trace, path = run_sim(config, tmp_path / "run.mcap", command_line="twip-hil sim")
    assert path == tmp_path / "run.mcap" and path.exists()
    assert not (tmp_path / "run.mcap.active").exists()
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = {
            c.topic: summary.statistics.channel_message_counts[c.id]
            for c in summary.channels.values()
        }
        assert counts == {"/control": 1200, "/loop": 1200, "/plant/truth": 1200, "/events": 2}
        metadata = {m.name: m for m in reader.iter_metadata()}
        assert set(metadata) == {"twip-hil.run", "twip-hil.channels"}
        meta = metadata["twip-hil.run"]
        channels = metadata["twip-hil.channels"].metadata
        assert sorted(json.loads(v)[0] for v in channels.values()) == sorted(counts)
        messages = {}
        events = []
        for _, channel, message in reader.iter_messages():
            data = json.loads(message.data)
            if channel.topic == "/events":
                events.append((message.log_time, data))
            else:
                messages.setdefault(channel.topic, data)
    assert meta.name == "twip-hil.run"
    assert meta.metadata["clock"] == "sim"
    assert meta.metadata["controller"] == "hinf"
    assert float(meta.metadata["rate_hz"]) == 100.0
    assert json.loads(meta.metadata["params"])["m"] == 3.75
    assert json.loads(meta.metadata["weights"])["gamma"] == 5.0
    assert json.loads(meta.metadata["config"])["sim"]["theta0_deg"] == 60.0
    control = messages["/control"]
    assert control["theta_rad"] == pytest.approx(math.radians(60))
    assert control["tau_sent_Nm"] == 8.0 and control["tau_asked_Nm"] > 8.0
    assert set(control["terms"]) >= {"KDsu", "KPrc", "Gamma_su_Nm", "Gamma_rc_Nm"}
    loop = messages["/loop"]
    assert loop["period_us"] == 10000.0 and loop["cycle"] == 0 and loop["compute_us"] > 0
    assert messages["/plant/truth"]["tau_Nm"] == 8.0
    anchor_ns = int(meta.metadata["anchor_wall_ns"])
    assert [(t - anchor_ns) / 1e9 for t, _ in events] == pytest.approx([5.0, 10.0])
    assert [event_category(e)[0] for _, e in events] == ["push", "push"]
    assert {e["name"] for _, e in events} == {"twip-hil"}
    assert len(trace.t_s) == 1200


def test_run_sim_logs_a_fall_as_a_fault(tmp_path):
    weak = dataclasses.replace(P, motor_torque_limit_Nm=1.0)
    trace, path = run_sim(SimConfig(theta0_deg=30.0), tmp_path / "fall.mcap", params=weak)
    assert trace.fault is not None
    with path.open("rb") as f:
        events = [
            json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/events"])
        ]
    assert [(event_category(e)[0], e["level"]) for e in events] == [("fault", 4)]
    assert "tilt beyond" in events[0]["message"]


def test_plot_panels_draws_the_run(tmp_path, fig4):
    out = plot_panels(
        tmp_path / "fig4.png",
        fig4.t_s,
        fig4.theta_rad,
        fig4.theta_dot_rad_s,
        fig4.phi_dot_rad_s,
        fig4.tau_Nm,
        marks=[push_mark(p.start_s, p.torque_Nm) for p in SCENARIOS["fig4"].pushes],
        extra_tau=("asked", fig4.tau_asked_Nm),
        tau_limit_Nm=8.0,
        dpi=40,
        size_in=(6.0, 4.0),
    )
    png = out.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert struct.unpack(">II", png[16:24]) == (240, 160)  # --size x --dpi


def _texts(fig) -> list[str]:
    """Every word on a figure: suptitle, axis titles and labels, annotations, legends."""
    out = [fig.get_suptitle()]
    for ax in fig.axes:
        out += [ax.get_title(loc="left"), ax.get_xlabel(), ax.get_ylabel()]
        out += [t.get_text() for t in ax.texts]
        if ax.get_legend() is not None:
            out += [t.get_text() for t in ax.get_legend().get_texts()]
    return out


def test_sim_and_replay_draw_the_paper_figure_alike(tmp_path, monkeypatch):
    draw = plot.panel_figure
    figures_out = []

    def keep(*a, **k):
        fig = draw(*a, **k)
        figures_out.append(fig)
        return fig

    monkeypatch.setattr(plot, "panel_figure", keep)
    log = tmp_path / "fig4.mcap"
    style = ["--dpi", "40", "--size", "10x6"]
    sim_cli = ["sim", "--scenario", "fig4", "--duration", "12", "--log", str(log)]
    result = runner.invoke(app, [*sim_cli, "--plot", str(tmp_path / "sim.png"), *style])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["replay", str(log), "--plot", str(tmp_path / "r.png"), *style])
    assert result.exit_code == 0, result.output
    sim_fig, replay_fig = figures_out
    assert _texts(sim_fig) == _texts(replay_fig)  # sim and replay label alike
    texts = _texts(sim_fig)
    assert texts[0] == "fig4 · nonlinear $H_\\infty$ · $\\theta_0$ = 60° · 100 Hz"
    assert [ax.get_ylabel() for ax in sim_fig.axes] == [
        r"$\theta$ [deg]", r"$\dot{\varphi}$ [rad/s]", r"$\dot{\theta}$ [deg/s]", r"$\tau$ [N m]",
    ]  # fmt: skip
    assert texts.count("+10.3") == 2 and texts.count("-10.3") == 2  # pushes at 5 and 10 s
    ax_tau = sim_fig.axes[3]
    assert ax_tau.get_ylim() == pytest.approx((-9.2, 9.2))  # the +-8 N m limit, not the asked
    asked = [line for line in ax_tau.get_lines() if line.get_label() == "asked (unsaturated)"]
    assert len(asked) == 1 and asked[0].get_alpha() < 0.5
    assert max(abs(v) for v in asked[0].get_ydata()) > 9.2  # so it is clipped there
    for name in ("sim.png", "r.png"):
        png = (tmp_path / name).read_bytes()
        assert struct.unpack(">II", png[16:24]) == (400, 240)


@pytest.mark.parametrize(
    ("option", "value"), [("--dpi", "5"), ("--size", "11"), ("--size", "0x3"), ("--size", "axb")]
)
def test_plot_style_bad_input_is_exit_2(tmp_path, option, value):
    result = runner.invoke(app, ["sim", "--log", str(tmp_path / "x.mcap"), option, value])
    assert result.exit_code == 2 and option in result.output
    assert not (tmp_path / "x.mcap").exists()


def test_plot_panels_rejects_mismatched_series(tmp_path):
    with pytest.raises(ValueError, match="tau_Nm has 1 samples, t_s has 2"):
        plot_panels(tmp_path / "x.png", [0, 1], [0, 0], [0, 0], [0, 0], [0])
    with pytest.raises(ValueError, match="empty"):
        plot_panels(tmp_path / "x.png", [], [], [], [], [])
    with pytest.raises(ValueError, match=r"must end in one of .*\.png"):
        plot_panels(tmp_path / "x.txt", [0.0], [0.0], [0.0], [0.0], [0.0])


def test_plot_without_matplotlib_says_how_to_install(monkeypatch, tmp_path):
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(PlotUnavailable, match=r"pip install 'twip-hil\[plot\]'"):
        check_target(tmp_path / "x.png")
    with pytest.raises(PlotUnavailable):
        plot_panels(tmp_path / "x.png", [0.0], [0.0], [0.0], [0.0], [0.0])


runner = CliRunner()


def test_sim_command_prints_the_contract_summary(tmp_path):
    log = tmp_path / "fig3.mcap"
    result = runner.invoke(app, ["sim", "--json", "--log", str(log)])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert set(summary) == {
        "duration_s",
        "cycles",
        "rate_hz",
        "period_us",
        "overruns",
        "theta_deg",
        "settling_time_s",
        "tau_Nm",
        "phi_dot_final_rad_s",
        "channels",
        "serial_errors",
        "faults",
        "target_rate_hz",
        "host_turn_latency_us",
        "rate_warning",
        "dry_run",
    }
    assert summary["cycles"] == 1000 and summary["rate_hz"] == pytest.approx(100.0)
    assert summary["target_rate_hz"] == 100.0 and summary["rate_warning"] is None
    assert summary["period_us"]["max"] == 10000.0
    assert summary["theta_deg"]["initial"] == pytest.approx(76.0)
    assert 2.0 < summary["settling_time_s"] < 5.0
    assert summary["tau_Nm"]["max_abs"] == 8.0 and summary["tau_Nm"]["saturated_fraction"] > 0
    assert summary["faults"] == [] and summary["dry_run"] is False
    assert log.exists()


def test_sim_command_default_log_readable_summary_and_plot(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = ["sim", "--theta0", "20", "--duration", "2", "--push", "1:3:0.1", "--plot", "p.png"]
    first = runner.invoke(app, args)
    second = runner.invoke(app, args)
    assert first.exit_code == 0 and second.exit_code == 0, first.output + second.output
    assert "logs/run-" in first.stdout and "settling" in first.stdout  # replay's readable report
    logs = sorted(p.name for p in (tmp_path / "logs").iterdir())
    assert len(logs) == 2 and all(re.fullmatch(r"run-\d{8}-\d{6}(-\d+)?\.mcap", n) for n in logs)
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--push", "5:10"], "--push '5:10': expected T:TORQUE:DURATION"),
        (["--scenario", "fig9"], "unknown scenario 'fig9'"),
        (["--controller", "pid"], "unknown controller 'pid'"),
        (["--rate", "-5"], "rate must be within 1..10000 Hz, got -5.0"),
        (["--plot", "out.txt"], "cannot plot to 'out.txt'"),
    ],
)
def test_sim_command_rejects_bad_usage_in_one_line(tmp_path, args, message):
    result = runner.invoke(app, ["sim", "--log", str(tmp_path / "x.mcap"), *args])
    assert result.exit_code == 2
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith(f"twip-hil sim: {message}")
    assert not (tmp_path / "x.mcap").exists()


def test_sim_command_refuses_to_overwrite_a_log(tmp_path):
    log = tmp_path / "x.mcap"
    log.write_bytes(b"keep")
    result = runner.invoke(app, ["sim", "--log", str(log)])
    assert result.exit_code == 2 and "exists" in result.stderr
    assert log.read_bytes() == b"keep"


def test_sim_command_exits_1_on_a_fall(tmp_path):
    log = tmp_path / "fall.mcap"
    result = runner.invoke(app, ["sim", "--json", "--log", str(log), "--push", "0:30:0.5"])
    assert result.exit_code == 1
    assert result.stderr.strip() == (
        "twip-hil sim: fault at t = 0.23 s: tilt beyond 100 degrees: the robot fell"
    )
    summary = json.loads(result.stdout)
    assert summary["faults"] == [
        {"t_s": pytest.approx(0.23), "message": "tilt beyond 100 degrees: the robot fell"}
    ]
