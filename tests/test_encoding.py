"""The log's JSON: orjson's where it is installed, the standard library's where it is not or
where orjson refuses a value. Both must write what reads back to the same values, bit for
bit, and a log written either way must verify."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from twip_hil.record import messages
from twip_hil.record.messages import (
    orjson_encode,
    orjson_encode_all,
    stdlib_encode,
    stdlib_encode_all,
    stdlib_int_array,
)

orjson = pytest.importorskip("orjson")

CASES = [
    {"theta_rad": 0.1, "terms": {"KDsu": 1.25, "Gamma_su_Nm": -0.5}, "controller": "hinf"},
    {"x": -0.0, "tiny": 5e-324, "big": 1.7976931348623157e308, "third": 1 / 3, "e": 1e16},
    {"nan": math.nan, "inf": [math.inf, -math.inf], "deep": {"v": [1.0, math.nan]}},
    {"np": np.float64(0.25), "i": np.int32(-7), "b": np.bool_(True), "a0": np.array(2.5)},
    {"huge": 2**70, "neg": -(2**63)},  # beyond orjson's 64 bits: the standard library writes it
    {"text": 'quote " backslash \\ tab \t é ∞', "flag": False, "none": None, 3: "int key"},
    {"timer_ticks": 2**32 - 1, "accel_mps2": (0.02, -0.01, -9.79), "empty": []},
]


def same(a, b) -> bool:
    """Equal values, floats bit for bit (so -0.0 is not 0.0)."""
    return repr(a) == repr(b) and type(a) is type(b)


@pytest.mark.parametrize("message", CASES)
def test_orjson_and_the_standard_library_write_the_same_values(message):
    fast, slow = orjson_encode(message), stdlib_encode(message)
    assert same(json.loads(fast), json.loads(slow))


def test_a_value_neither_can_log_is_a_type_error_naming_it():
    for encode in (orjson_encode, stdlib_encode):
        with pytest.raises(TypeError, match="cannot log a object"):
            encode({"x": object()})
    for encode_all in (orjson_encode_all, stdlib_encode_all):
        with pytest.raises(TypeError, match="cannot log a object"):
            encode_all(iter([CASES[0], {"x": object()}]))


@pytest.mark.parametrize("k", range(len(CASES) + 1))
def test_a_batch_is_encoded_as_each_message_alone(k):
    """orjson mapped over a batch, and the batch again a message at a time when it refuses
    one (the integer beyond 64 bits), write what each message alone writes."""
    batch = CASES[:k] + CASES[:k]
    assert orjson_encode_all(iter(batch)) == [orjson_encode(m) for m in batch]
    assert stdlib_encode_all(iter(batch)) == [stdlib_encode(m) for m in batch]


@pytest.mark.parametrize("values", [[], [0], [3, 1, 2], [-5, 0, 2**40], (7, 8)])
def test_integer_arrays_are_the_same_either_way(values):
    assert stdlib_int_array(values) == orjson.dumps(values)


def test_orjson_is_used_where_it_is_installed():
    assert messages.encode_message is orjson_encode and messages.int_array is orjson.dumps
    assert messages.encode_messages is orjson_encode_all


BLOCKED = (
    "import runpy, sys; sys.modules['orjson'] = None; sys.argv = ['twip-hil', *sys.argv[1:]]; "
    "from twip_hil.record import messages; "
    "assert messages.encode_message is messages.stdlib_encode; "
    "assert messages.encode_messages is messages.stdlib_encode_all; "
    "runpy.run_module('twip_hil', run_name='__main__')"
)


def test_a_run_logged_without_orjson_replays_and_verifies(tmp_path):
    """The emulated robot's run, every byte and message encoded by the standard library."""
    log = tmp_path / "stdlib.mcap"
    cli = [sys.executable, "-c", BLOCKED]
    run = subprocess.run(
        [*cli, "run", "--clock", "sim", "--duration", "0.3", "--log", str(log), "--json"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    verify = subprocess.run(
        [*cli, "replay", "--verify", str(log)], capture_output=True, text=True, timeout=120
    )
    assert verify.returncode == 0, verify.stderr
    assert "verify: /drive/left: " in verify.stdout and "bit for bit" in verify.stdout
