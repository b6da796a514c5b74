"""Foxglove channels: the one place their topics, schema names and JSON schemas are spelled.

One channel per rig and stream, each message stamped with its **sample** time (the
message's log time, ns, and its ``t`` field, s), units in the schemas' descriptions:

* ``/derivscope/rig/<rig>/position``: measured position, the references (one a sample)
* ``/derivscope/rig/<rig>/estimates``: every method's estimates and errors (one a sample)
* ``/derivscope/rig/<rig>/metrics``: rolling MSE and STD per method (one a scoring)
* ``/derivscope/rig/<rig>/loop``, ``.../loop_figures``: the rig's position loop, for a
  rig that publishes one (one a sample; one a scoring)
* ``/derivscope/rig/<rig>/log``, ``/derivscope/service/log``: ``foxglove.Log`` lines

The method fields are objects keyed by method name (``methods.backward.velocity``), so a
method variant added while serving changes no schema.
"""

from __future__ import annotations

import json

from estimators import QUANTITIES

PREFIX = "/derivscope"
SERVICE_LOG = f"{PREFIX}/service/log"
QUANTITY_UNIT = {"velocity": "m/s", "acceleration": "m/s^2"}


def rig_topic(rig: str, stream: str) -> str:
    """``/derivscope/rig/<rig>/<stream>``, ``stream`` one of :data:`RIG_STREAMS`."""
    return f"{PREFIX}/rig/{rig}/{stream}"


def _number(description: str) -> dict:
    return {"type": ["number", "null"], "description": description}  # null: no value (NaN)


def _time() -> dict:
    return {"type": "number", "description": "sample time, s (the message's log time)"}


def _signal(what: str) -> dict:
    return {
        "type": ["object", "null"],
        "description": f"{what} (null: the stream carries none)",
        "properties": {
            "position": _number("m"),
            "velocity": _number("m/s"),
            "acceleration": _number("m/s^2"),
        },
    }


_ESTIMATE = {
    "type": "object",
    "properties": {
        **{q: _number(f"estimated {q}, {QUANTITY_UNIT[q]}") for q in QUANTITIES},
        **{
            f"{q}_error": _number(f"{q} estimate minus the reference, {QUANTITY_UNIT[q]}")
            for q in QUANTITIES
        },
        "delay": {
            "type": "number",
            "description": "s a smoother's value is late: the value at t is of t - delay",
        },
    },
}

_FIGURES = {
    "type": "object",
    "properties": {
        q: {
            "type": "object",
            "properties": {
                "mse": _number(f"rolling MSE of the {q} error, ({QUANTITY_UNIT[q]})^2"),
                "std": _number(f"rolling STD of the {q} error, {QUANTITY_UNIT[q]}"),
            },
        }
        for q in QUANTITIES
    },
}

_ROW = {
    "type": "object",
    "properties": {
        "method": {"type": "string"},
        "t": _time(),
        **{
            f"{q}_{s}": _number(
                f"rolling {s.upper()} of the {q} error, "
                + (f"({QUANTITY_UNIT[q]})^2" if s == "mse" else QUANTITY_UNIT[q])
            )
            for q in QUANTITIES
            for s in ("mse", "std")
        },
    },
}

_LOOP_FIGURE = {
    "type": "object",
    "properties": {
        "rolling": _number("over the rolling window"),
        "steady": _number("over the steady state"),
    },
}

#: schema name -> JSON schema, by stream
SCHEMAS: dict[str, tuple[str, dict]] = {
    "position": (
        "derivscope.Position",
        {
            "type": "object",
            "description": "one position sample and the references it carries",
            "properties": {
                "t": _time(),
                "measured": _number("measured position, m"),
                "analytic": _signal("the reference trajectory's own derivatives"),
                "truth": _signal("the plant's state (simulated rigs)"),
            },
        },
    ),
    "estimates": (
        "derivscope.Estimates",
        {
            "type": "object",
            "description": "every method's estimates of one sample",
            "properties": {
                "t": _time(),
                "reference": {
                    "type": ["string", "null"],
                    "description": "the reference the errors are against (null: none)",
                },
                "methods": {"type": "object", "additionalProperties": _ESTIMATE},
            },
        },
    ),
    "metrics": (
        "derivscope.Metrics",
        {
            "type": "object",
            "description": "rolling error figures per method at sample time t",
            "properties": {
                "t": _time(),
                "reference": {"type": "string", "description": "what the errors are against"},
                "methods": {"type": "object", "additionalProperties": _FIGURES},
                "table": {
                    "type": "array",
                    "description": "the same figures, a row per method (the Table panel)",
                    "items": _ROW,
                },
            },
        },
    ),
    "loop": (
        "derivscope.Loop",
        {
            "type": "object",
            "description": "the rig's position loop at one sample",
            "properties": {
                "t": _time(),
                "u": _number("valve command, V"),
                "sigma": _number("sliding variable, m/s"),
                "e": _number("tracking error, m"),
            },
        },
    ),
    "loop_figures": (
        "derivscope.LoopFigures",
        {
            "type": "object",
            "description": "the position loop's figures at sample time t",
            "properties": {
                "t": _time(),
                "feedback": {"type": ["string", "null"], "description": "the loop's estimator"},
                "unstable": {"type": ["string", "null"], "description": "why it is lost"},
                "rms_tracking": {**_LOOP_FIGURE, "description": "RMS tracking error, m"},
                "rms_chattering": {**_LOOP_FIGURE, "description": "RMS chattering, m"},
                "valve_tv": {**_LOOP_FIGURE, "description": "valve activity, V/s"},
            },
        },
    ),
    "log": (
        "foxglove.Log",  # Foxglove's own log message (its Log panel reads it), in JSON
        {
            "type": "object",
            "description": "a line of the rig's or the service's log",
            "properties": {
                "timestamp": {
                    "type": "object",
                    "description": "sample time of the line",
                    "properties": {
                        "sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
                    },
                },
                "level": {
                    "type": "integer",
                    "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal",
                    "enum": [0, 1, 2, 3, 4, 5],
                },
                "message": {"type": "string"},
                "name": {"type": "string", "description": "the rig, or 'service'"},
                "file": {"type": "string"},
                "line": {"type": "integer", "minimum": 0},
            },
        },
    ),
}
RIG_STREAMS = tuple(SCHEMAS)
LOG_LEVEL = {"INFO": 2, "WARN": 3}  # the recording's log levels as foxglove.Log's


def schema_bytes(stream: str) -> bytes:
    """The JSON schema of ``stream``'s messages, as a channel registers it."""
    return json.dumps(SCHEMAS[stream][1], separators=(",", ":")).encode()


def rig_topics(rig: str) -> list[str]:
    """Every channel a rig may have (``loop``/``loop_figures`` only with a loop)."""
    return [rig_topic(rig, s) for s in RIG_STREAMS]
