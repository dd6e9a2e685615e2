"""Controller SPECs: built-ins, entry points, modules and files, and what a bad one says."""

import importlib.metadata
import math
import sys
import textwrap

import pytest

import twip_hil
from twip_hil import Controller, TwipParams
from twip_hil.control import loading
from twip_hil.control.controller import HInfController, LqrController
from twip_hil.control.loading import ControllerSpecError, build, resolve

P = TwipParams()

PD_SOURCE = textwrap.dedent(
    """
    class PD:
        name = "pd"

        def __init__(self, params, rate_hz, kp=40.0, kd=4.0):
            self.kp, self.kd, self.rate_hz = kp, kd, rate_hz

        def torque(self, theta, theta_dot, phi_dot, phi_dot_ref=0.0):
            return self.kp * theta + self.kd * theta_dot
    """
)


@pytest.fixture
def pd_file(tmp_path):
    path = tmp_path / "pd.py"
    path.write_text(PD_SOURCE)
    return path


def test_builtins_by_name_take_their_options():
    hinf, source = build("hinf", P, 100.0, {"gamma": 7.0})
    assert isinstance(hinf, HInfController) and hinf.weights.gamma == 7.0
    assert source.target == "twip_hil.control.controller:hinf"
    assert (source.sha256, source.version) == (None, twip_hil.__version__)
    lqr, _ = build("lqr", P, 100.0, {"r": 2.0})
    assert isinstance(lqr, LqrController)
    assert lqr.gains != build("lqr", P, 100.0)[0].gains


def test_builtins_are_registered_as_entry_points():
    names = {e.name for e in importlib.metadata.entry_points(group=loading.ENTRY_POINT_GROUP)}
    assert {"hinf", "lqr"} <= names


def test_a_file_spec_builds_with_options_and_gets_an_evaluate(pd_file):
    controller, source = build(f"{pd_file}:PD", P, 250.0, {"kp": 10.0})
    assert isinstance(controller, Controller)
    assert controller.name == "pd"
    assert controller.evaluate(0.1, 0.0, 0.0, 0.0) == (pytest.approx(1.0), {})
    assert controller.inner.rate_hz == 250.0
    assert source.sha256 == loading.source_sha256(pd_file)
    assert source.target.endswith("pd.py:PD")


def test_a_changed_file_loads_afresh(pd_file):
    first, _ = build(f"{pd_file}:PD", P, 100.0)
    pd_file.write_text(PD_SOURCE.replace("kp=40.0", "kp=1.0"))
    second, source = build(f"{pd_file}:PD", P, 100.0)
    assert first.torque(0.1, 0, 0) == pytest.approx(4.0)
    assert second.torque(0.1, 0, 0) == pytest.approx(0.1)
    assert source.sha256 == loading.source_sha256(pd_file)


def test_a_module_spec(tmp_path, monkeypatch):
    (tmp_path / "mylab_ctrl.py").write_text(PD_SOURCE)
    monkeypatch.syspath_prepend(str(tmp_path))
    controller, source = build("mylab_ctrl:PD", P, 100.0)
    assert controller.name == "pd" and source.target == "mylab_ctrl:PD"
    assert source.sha256 == loading.source_sha256(tmp_path / "mylab_ctrl.py")
    sys.modules.pop("mylab_ctrl", None)


def test_an_entry_point_spec_resolves_through_the_group(tmp_path, monkeypatch):
    (tmp_path / "plugin_ctrl.py").write_text(PD_SOURCE)
    monkeypatch.syspath_prepend(str(tmp_path))

    class Dist:
        version = "1.2.3"

    entry = importlib.metadata.EntryPoint("mypd", "plugin_ctrl:PD", loading.ENTRY_POINT_GROUP)
    object.__setattr__(entry, "dist", Dist())
    real = importlib.metadata.entry_points

    def entry_points(**select):
        if select.get("group") == loading.ENTRY_POINT_GROUP:
            found = [e for e in (entry,) if select.get("name") in (None, e.name)]
            return importlib.metadata.EntryPoints(found)
        return real(**select)

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    controller, source = build("mypd", P, 100.0)
    assert controller.name == "pd"
    assert (source.target, source.version) == ("plugin_ctrl:PD", "1.2.3")
    sys.modules.pop("plugin_ctrl", None)


@pytest.mark.parametrize(
    ("spec", "source", "options", "says"),
    [
        ("nosuch", None, None, "unknown controller 'nosuch': choose one of hinf, lqr"),
        ("{dir}/missing.py:PD", None, None, "No such file"),
        ("{file}:PD", "class PD(:\n", None, "SyntaxError (line 1)"),
        ("{file}:Nope", PD_SOURCE, None, "has no attribute 'Nope'"),
        ("{file}:PD", PD_SOURCE, {"kq": 1}, "bad options"),
        ("{file}:PD", "raise RuntimeError('no hardware here')\n", None, "no hardware here"),
        ("{file}:f", "def f(params, rate_hz):\n    return 3\n", None, "no torque() method"),
        ("{file}:f", "class C:\n  def torque(s, *a): return 0\nf = lambda p, r: C()\n", None,
         "has no name"),
        ("twip_hil_nosuch_module:X", None, None, "cannot import twip_hil_nosuch_module"),
        ("hinf", None, {"gamma": -1.0}, "gamma must be a positive number"),
    ],
)  # fmt: skip
def test_a_bad_spec_is_one_line_naming_it(tmp_path, spec, source, options, says):
    file = tmp_path / "ctrl.py"
    if source is not None:
        file.write_text(source)
    spec = spec.format(dir=tmp_path, file=file)
    with pytest.raises(ControllerSpecError) as caught:
        build(spec, P, 100.0, options)
    message = str(caught.value)
    assert says in message and "\n" not in message


def test_file_specs_are_told_from_module_specs():
    assert loading.is_file_spec("ctrl.py:PD") and loading.is_file_spec("lab/ctrl:PD")
    assert not loading.is_file_spec("lab.ctrl:PD") and not loading.is_file_spec("hinf")
    factory, _ = resolve("lqr")
    assert math.isfinite(factory(P, 100.0).torque(0.1, 0.0, 0.0))


@pytest.mark.parametrize(
    ("text", "option"),
    [
        ("kp=40", ("kp", 40)),
        ("kp = 4.5", ("kp", 4.5)),
        ("gains=[1, 2.5]", ("gains", [1, 2.5])),
        ('mode="fast"', ("mode", "fast")),
        ("mode=fast", ("mode", "fast")),
        ("on=true", ("on", True)),
    ],
)
def test_controller_options_are_toml_values(text, option):
    assert loading.parse_option(text) == option


@pytest.mark.parametrize("text", ["kp", "=3", "kp=1e", "kp=[1,", "k p=1"])
def test_a_bad_controller_option_is_one_line(text):
    with pytest.raises(ControllerSpecError, match="--controller-opt"):
        loading.parse_option(text)


def test_a_changed_source_is_named(pd_file):
    _, then = build(f"{pd_file}:PD", P, 100.0)
    pd_file.write_text(PD_SOURCE + "# tuned\n")
    _, now = build(f"{pd_file}:PD", P, 100.0)
    assert now.changes_since(then.to_dict()).startswith(f"its sha256 was {then.sha256[:12]}")
    assert then.changes_since(then.to_dict()) is None
    _, builtin = build("hinf", P, 100.0)
    assert builtin.changes_since({"version": "0.0.1"}) == (
        f"its version was 0.0.1 in the run, is {twip_hil.__version__} now"
    )


def test_hinf_takes_the_weights_under_its_options():
    from twip_hil.control.controller import HInfWeights

    weights = HInfWeights(gamma=6.0, w2r=10.0)
    assert loading.options_for("hinf", {"gamma": 7.0}, weights)["gamma"] == 7.0
    assert loading.options_for("hinf", {}, weights)["w2r"] == 10.0
    assert loading.options_for("lqr", {"r": 2.0}, weights) == {"r": 2.0}


def test_a_fifo_or_device_is_refused_not_read(tmp_path):
    import os

    fifo = tmp_path / "ctrl.py"
    os.mkfifo(fifo)
    for spec in (f"{fifo}:PD", "/dev/zero:PD"):
        with pytest.raises(ControllerSpecError, match="not a regular file"):
            build(spec, P, 100.0)


def test_the_bytes_hashed_are_the_bytes_run(pd_file):
    controller, source = build(f"{pd_file}:PD", P, 100.0)
    module = sys.modules[type(controller.inner).__module__]
    assert module.__file__ == str(pd_file.resolve())
    assert source.sha256 == loading.source_sha256(pd_file)
