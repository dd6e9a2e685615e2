"""--verify's shortcut for /imu samples: equal keys exactly where the field-by-field,
bit-for-bit comparison says equal."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from twip_hil.record.verify import _imu_key, _same

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
like_a_float = st.one_of(
    finite,
    st.sampled_from([0.0, -0.0, 1.0, -1.0]),
    st.integers(-3, 3),
    st.booleans(),
    st.none(),
    st.just("1.0"),
    st.just(2**53 + 1),
    st.floats(),
)


def frame(values: list[float], ticks: int) -> dict:
    return {
        "roll_rad": values[0],
        "pitch_rad": values[1],
        "yaw_rad": values[2],
        "accel_mps2": values[3:6],
        "rate_rad_s": values[6:9],
        "timer_ticks": ticks,
    }


@given(st.lists(finite, min_size=9, max_size=9), st.integers(0, 2**16), st.data())
def test_imu_keys_agree_with_same(values, ticks, data):
    decoded = frame(values, ticks)
    logged = frame(list(values), ticks)
    for _ in range(data.draw(st.integers(0, 3))):
        i = data.draw(st.integers(0, 8))
        numbers = _numbers(logged)
        numbers[i] = data.draw(like_a_float)
        logged = frame(numbers, logged["timer_ticks"])
    logged["timer_ticks"] = data.draw(st.sampled_from([ticks, ticks + 1, float(ticks), True]))
    if data.draw(st.booleans()):
        logged["accel_mps2"] = tuple(logged["accel_mps2"])
    if data.draw(st.booleans()):
        logged[data.draw(st.sampled_from(["extra", "rate_rad_s"]))] = [0.0, 0.0]
    key = _imu_key(logged)
    if key is not None:
        assert (key == _imu_key(decoded)) == _same(logged, decoded)
    assert _imu_key(decoded) is not None


def _numbers(sample: dict) -> list:
    return [
        sample["roll_rad"],
        sample["pitch_rad"],
        sample["yaw_rad"],
        *sample["accel_mps2"],
        *sample["rate_rad_s"],
    ]


def test_a_negative_zero_is_not_a_zero():
    decoded = frame([0.0] * 9, 7)
    logged = frame([0.0] * 8 + [-0.0], 7)
    assert _imu_key(logged) != _imu_key(decoded) and not _same(logged, decoded)
    assert _imu_key(frame([0] * 9, 7)) == _imu_key(decoded)  # JSON's 0 is 0.0's bits
