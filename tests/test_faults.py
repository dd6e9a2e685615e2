import pytest
from hypothesis import given
from hypothesis import strategies as st

from fakes import faults
from fakes.faults import DeviceFaults, FaultSpec, LineFaults, overlay, parse_fault, parse_faults


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("imu:corrupt=1e-3", FaultSpec("imu", line=LineFaults(corrupt_p=1e-3))),
        ("left:fault=overcurrent@5s", FaultSpec("left", device=DeviceFaults(overcurrent_at_s=5.0))),
        ("right:overcurrent@250ms", FaultSpec("right", device=DeviceFaults(overcurrent_at_s=0.25))),
        ("drives:overcurrent=7", FaultSpec("drives", device=DeviceFaults(overcurrent_at_s=7.0))),
        ("imu:silent@2s", FaultSpec("imu", device=DeviceFaults(silent_at_s=2.0))),
        ("imu:silent=2.5", FaultSpec("imu", device=DeviceFaults(silent_at_s=2.5))),
        ("imu:fault=silent@1s", FaultSpec("imu", device=DeviceFaults(silent_at_s=1.0))),
        ("imu:stall=3s+0.5s", FaultSpec("imu", line=LineFaults(stalls=((3.0, 0.5),)))),
        ("imu:latency=5ms", FaultSpec("imu", line=LineFaults(latency_s=0.005))),
        ("drives:latency_timer=16ms", FaultSpec("drives", line=LineFaults(latency_timer_s=0.016))),
        ("left:latency_timer=0.001", FaultSpec("left", line=LineFaults(latency_timer_s=0.001))),
        ("left:disconnect=20", FaultSpec("left", line=LineFaults(disconnect_at_s=20.0))),
        ("left:hangup=1.5s", FaultSpec("left", line=LineFaults(hangup_at_s=1.5))),
        ("left:respond=2ms", FaultSpec("left", device=DeviceFaults(respond_s=0.002))),
        ("drives:respond=0.5", FaultSpec("drives", device=DeviceFaults(respond_s=0.5))),
        ("imu:respond=3ms", FaultSpec("imu", device=DeviceFaults(respond_s=0.003))),
        (
            "right:latency=1ms,respond=4ms",
            FaultSpec(
                "right", line=LineFaults(latency_s=0.001), device=DeviceFaults(respond_s=4e-3)
            ),
        ),
        (
            " Right : drop=0.01 , latency=2ms, stall=1+100ms ,stall=4s+1s",
            FaultSpec(
                "right",
                line=LineFaults(drop_p=0.01, latency_s=0.002, stalls=((1.0, 0.1), (4.0, 1.0))),
            ),
        ),
    ],
)
def test_valid_specs(text, expected):
    assert parse_fault(text) == expected


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("imu", "ROLE:KEY=VALUE"),
        ("gps:drop=0.1", "'gps'"),
        ("imu:drop=1.5", "drop=1.5"),
        ("imu:corrupt=-0.1", "corrupt"),
        ("imu:drop=often", "'often'"),
        ("imu:drop=nan", "'nan'"),
        ("imu:latency=-2ms", "'-2ms'"),
        ("imu:latency=5min", "'5min'"),
        ("imu:latency_timer=0", "at most 255 ms"),
        ("imu:latency_timer=300ms", "at most 255 ms"),
        ("left:respond=-1ms", "'-1ms'"),
        ("left:respond=soon", "'soon'"),
        ("left:respond=inf", "respond"),
        ("left:respond@2s", "'respond'"),
        ("imu:stall=3s", "stall=T+DURATION"),
        ("imu:stall=3s+", "stall"),
        ("imu:jitter=1", "'jitter'"),
        ("imu:overcurrent@5s", "'overcurrent'"),
        ("left:silent@5s", "'silent'"),
        ("left:fault=melt@5s", "'melt'"),
        ("left:fault=overcurrent", "fault=EVENT@TIME"),
        ("left:drop=", "missing value"),
        ("left:drop=0.1,", "empty item"),
        ("left:", "empty item"),
        ("left:nonsense", "'nonsense'"),
    ],
)
def test_invalid_specs_name_the_bad_part(text, names):
    with pytest.raises(ValueError) as excinfo:
        parse_fault(text)
    message = str(excinfo.value)
    assert names in message
    assert repr(text) in message
    assert "\n" not in message


def test_several_specs_merge_per_role_in_order():
    merged = parse_faults(
        [
            "imu:corrupt=0.1,stall=1+1",
            "left:overcurrent@5s",
            "imu:corrupt=0,drop=0.2,stall=5+1",
            "imu:silent@9s",
        ]
    )
    assert set(merged) == {"imu", "left"}
    assert merged["imu"] == FaultSpec(
        "imu",
        line=LineFaults(corrupt_p=0.0, drop_p=0.2, stalls=((1.0, 1.0), (5.0, 1.0))),
        device=DeviceFaults(silent_at_s=9.0),
    )
    assert merged["left"].device.overcurrent_at_s == 5.0


def test_a_key_given_twice_in_one_spec_keeps_the_last():
    assert parse_fault("imu:drop=0.1,drop=0.3").line.drop_p == 0.3


@pytest.mark.parametrize(
    ("t_s", "silenced"),
    [
        (0.0, False),
        (1.0, True),
        (1.49, True),
        (1.5, False),
        (9.99, False),
        (10.0, True),
        (1e6, True),
    ],
)
def test_line_silenced_during_stalls_and_after_disconnect(t_s, silenced):
    faults = LineFaults(stalls=((1.0, 0.5),), disconnect_at_s=10.0)
    assert faults.silenced(t_s) is silenced


ROLE_PREFIXED = st.builds(
    lambda role, rest: f"{role}:{rest}",
    st.sampled_from(["imu", "left", "right", "drives"]),
    st.text(alphabet="=@+,.:-0123456789emsfaultcorpdisilenthangover", max_size=30),
)


@given(st.text(max_size=40) | ROLE_PREFIXED)
def test_garbage_gives_a_value_error_or_a_spec(text):
    try:
        spec = parse_fault(text)
    except ValueError:
        return
    assert spec.role in ("imu", "left", "right", "drives")


def test_overlay_puts_the_particular_over_the_general():
    general = LineFaults(drop_p=0.1, latency_s=0.002, stalls=((1.0, 1.0),))
    particular = LineFaults(drop_p=0.3, stalls=((5.0, 0.5),), disconnect_at_s=9.0)
    assert overlay(general, particular) == LineFaults(
        drop_p=0.3, latency_s=0.002, stalls=((1.0, 1.0), (5.0, 0.5)), disconnect_at_s=9.0
    )
    assert overlay(DeviceFaults(overcurrent_at_s=3.0), DeviceFaults()) == DeviceFaults(
        overcurrent_at_s=3.0
    )


def test_the_grammar_lists_the_response_delay_apart_from_the_line_latency():
    grammar = faults.__doc__
    assert "respond=DUR" in grammar
    assert "latency=DUR" in grammar
    assert "left:respond=2ms" in grammar
