"""The log's topics and their JSON Schemas: one schema per topic kind, self-contained (no
``$ref``), so Foxglove and every MCAP reader can turn the JSON messages into fields.

Foxglove's parser (its app and the open-source fork) takes exactly one ``type`` per field,
and ``properties`` for every object: a value that is not always there is left out of the
message and out of ``required``, never typed ``["integer", "null"]``.
"""

from __future__ import annotations

import json
import re
from typing import Any

from twip_hil.control.controller import HINF_TERMS, LQR_TERMS
from twip_hil.errors import UsageError


def _obj(
    properties: dict[str, Any], description: str, optional: tuple[str, ...] = ()
) -> dict[str, Any]:
    return {
        "type": "object",
        "description": description,
        "properties": properties,
        "required": [name for name in properties if name not in optional],
    }


def _num(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _int(description: str) -> dict[str, Any]:
    return {"type": "integer", "description": description}


def _int_array(description: str) -> dict[str, Any]:
    return {"type": "array", "items": {"type": "integer"}, "description": description}


def _vec3(description: str) -> dict[str, Any]:
    items = {"type": "number"}
    return {
        "type": "array",
        "items": items,
        "minItems": 3,
        "maxItems": 3,
        "description": description,
    }


# One JSON Schema per topic kind, self-contained (no $ref) so every MCAP tool can use it.
SCHEMAS: dict[str, dict[str, Any]] = {
    "twip_hil.Imu": _obj(
        {
            "roll_rad": _num("roll angle"),
            "pitch_rad": _num("pitch angle: the pendulum inclination theta, + leaning forward"),
            "yaw_rad": _num("yaw angle"),
            "accel_mps2": _vec3("acceleration x, y, z"),
            "rate_rad_s": _vec3("angular rate x, y, z; y is theta_dot"),
            "timer_ticks": _int("the IMU's own timer"),
        },
        "A decoded 3DM-GX1 sample in SI units",
    ),
    "twip_hil.DriveState": _obj(
        {
            "velocity_rpm": _int(
                "motor velocity as reported (0x606C), drive polarity included; absent when "
                "not read this cycle (the statusword or current read takes its place)"
            ),
            "current_mA": _int("actual current (0x6078) as reported; absent if not read"),
            "statusword": _int("CiA-402 statusword (0x6041), absent if not read"),
        },
        "An EPOS drive's state as read back: the fields read this cycle",
        optional=("velocity_rpm", "current_mA", "statusword"),
    ),
    "twip_hil.DriveCommand": _obj(
        {
            "current_mA": _int("current setpoint sent (0x2030)"),
            "controlword": _int(
                "controlword sent with it (0x6040), only by the shutdown: 6, power stage off"
            ),
        },
        "A current setpoint sent to an EPOS drive (the shutdown's: with the controlword)",
        optional=("controlword",),
    ),
    "twip_hil.Control": _obj(
        {
            "theta_rad": _num("inclination from upright"),
            "theta_dot_rad_s": _num("inclination rate"),
            "phi_dot_rad_s": _num("wheel angular velocity, mean of both wheels"),
            "phi_dot_ref_rad_s": _num("wheel velocity reference"),
            "tau_asked_Nm": _num("torque the controller asked for, both motors"),
            "tau_sent_Nm": _num("torque sent after saturation, both motors"),
            "controller": {"type": "string", "enum": ["hinf", "lqr"]},
            "terms": {
                "type": "object",
                "description": "the control law's intermediate terms (hinf) or gains (lqr)",
                "properties": {name: {"type": "number"} for name in (*HINF_TERMS, *LQR_TERMS)},
                "additionalProperties": {"type": "number"},
            },
        },
        "One control cycle: inputs, intermediate terms and torques",
    ),
    "twip_hil.Loop": _obj(
        {
            "cycle": _int("cycle number from 0"),
            "period_us": _num("time since the previous cycle started"),
            "compute_us": _num("time spent in the control law"),
            "io_us": _num("time spent on serial I/O"),
            "overrun": {"type": "boolean", "description": "the cycle exceeded its period"},
            "missed": _int("cycles skipped to catch up"),
            "wake_late_us": _num(
                "how late the cycle started after its deadline: the machine's stalls, or the "
                "previous cycle's overrun"
            ),
            "cpu_us": _num("CPU time of the loop's thread in this cycle, up to this message"),
            "gc_in_cycle": _int("garbage collections that ran inside the cycle (the goal: 0)"),
        },
        "Timing of one control cycle",
    ),
    "twip_hil.PlantTruth": _obj(
        {
            "phi_rad": _num("wheel angle"),
            "theta_rad": _num("inclination"),
            "phi_dot_rad_s": _num("wheel angular velocity"),
            "theta_dot_rad_s": _num("inclination rate"),
            "tau_Nm": _num("motor torque applied to the plant"),
            "tau_push_Nm": _num("disturbance torque applied to the pendulum"),
        },
        "The emulated plant's exact state (emulated runs only)",
    ),
    "twip_hil.SerialChunk": _obj(
        {
            "data": {
                "type": "string",
                "contentEncoding": "base64",
                "description": "the raw bytes of every chunk, back to back",
            },
            "chunk_bytes": _int_array("bytes in each chunk, in order"),
            "chunk_offset_ns": _int_array(
                "each chunk's time after this message's log_time (the first chunk's): a read's "
                "when it was issued, a write's when it was issued"
            ),
            "chunk_seq": _int_array(
                "each chunk's index on its line, counted over both directions: rx and tx "
                "merge in the order the host saw them"
            ),
        },
        "Chunks of raw bytes read from or written to a serial port, with their times",
    ),
    "foxglove.Log": _obj(
        {
            "timestamp": {
                "type": "object",
                "title": "time",
                "properties": {
                    "sec": {"type": "integer", "minimum": 0},
                    "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
                },
            },
            "level": {
                "title": "foxglove.LogLevel",
                "oneOf": [
                    {"title": title, "const": value}
                    for value, title in enumerate(
                        ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL")
                    )
                ],
            },
            "message": {
                "type": "string",
                "description": "'CATEGORY: text', the category one of fault, state, warning, "
                "push, serial_error",
            },
            "name": {
                "type": "string",
                "description": "who logged it: twip-hil, or the device role of a serial error",
            },
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        },
        "A log message: faults, state changes, warnings",
    ),
}
for _name, _schema in SCHEMAS.items():
    _schema["title"] = _name

_TOPIC_KINDS = (
    (re.compile(r"/imu"), "twip_hil.Imu"),
    (re.compile(r"/drive/[a-z0-9_]+/state"), "twip_hil.DriveState"),
    (re.compile(r"/drive/[a-z0-9_]+/command"), "twip_hil.DriveCommand"),
    (re.compile(r"/control"), "twip_hil.Control"),
    (re.compile(r"/loop"), "twip_hil.Loop"),
    (re.compile(r"/plant/truth"), "twip_hil.PlantTruth"),
    (re.compile(r"/events"), "foxglove.Log"),
    (re.compile(r"/serial/[a-z0-9_]+/(rx|tx)"), "twip_hil.SerialChunk"),
)


def run_topics(roles: list[str], *, truth: bool) -> list[str]:
    """Every topic a run on the ports of ``roles`` writes (``truth``: an emulated plant)."""
    topics = ["/imu", "/control", "/loop", "/events"]
    topics += [
        f"/drive/{side}/{kind}" for side in ("left", "right") for kind in ("state", "command")
    ]
    topics += [f"/serial/{role}/{way}" for role in roles for way in ("rx", "tx")]
    return topics + (["/plant/truth"] if truth else [])


def schema_data(kind: str) -> bytes:
    """The jsonschema of ``kind`` as a log holds it."""
    return json.dumps(SCHEMAS[kind], separators=(",", ":")).encode()


def schema_for_topic(topic: str) -> str:
    """The schema name of a contract topic; ValueError for a topic outside the contract."""
    for pattern, name in _TOPIC_KINDS:
        if pattern.fullmatch(topic):
            return name
    raise UsageError(f"topic {topic!r} is not a twip-hil log topic")
