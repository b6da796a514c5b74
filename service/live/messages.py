"""What the service publishes: keys and schemas of estimates, metrics and status, and
the rejection kinds its counters use. Encoding is ``orjson`` (numpy arrays written
directly; NaN, a sample a method cannot estimate yet, becomes ``null``)."""

from __future__ import annotations

import numpy as np
import orjson

from plant.wire import DECODE_KINDS, PREFIX, json_default

from .group import DEFAULT_GROUP, member_key

ESTIMATE_SCHEMA = "derivscope.estimate/1"
METRICS_SCHEMA = "derivscope.metrics/1"
STATUS_SCHEMA = "derivscope.status/3"

#: counters of rejected input, in the order the status lists them
REJECT_KINDS = (
    *DECODE_KINDS,
    "gap",
    "duplicate",
    "seq_jump",
    "h_change",
    "too_many_rigs",
    "bad_params",
    "overload",
    "callback_error",
)

_OPTS = orjson.OPT_SERIALIZE_NUMPY


def estimate_key(rig: str, method: str) -> str:
    return f"{PREFIX}/rig/{rig}/estimate/{method}"


def metrics_key(rig: str) -> str:
    return f"{PREFIX}/rig/{rig}/metrics"


def status_key(name: str, group: str = DEFAULT_GROUP) -> str:
    """The status queryable of member ``name`` of ``group``."""
    return f"{member_key(group, name)}/status"


def group_status_keys(group: str) -> str:
    """Every member's status in ``group`` (one query)."""
    return f"{PREFIX}/service/{group}/**"


def encode_json(obj: dict) -> bytes:
    """Compact JSON bytes; NaN and infinities are written as null (any parser reads them)."""
    return orjson.dumps(obj, default=json_default, option=_OPTS)


def encode_estimate(
    rig: str,
    method: str,
    seq: int,
    t: np.ndarray,
    p: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    service: str = "",
) -> bytes:
    """A ``derivscope.estimate/1`` message for samples ``seq ..``: position (m), velocity
    (m/s), acceleration (m/s^2); samples a method cannot estimate yet are null.
    ``service`` names the group member that computed it."""
    return orjson.dumps(
        {
            "schema": ESTIMATE_SCHEMA,
            "rig": rig,
            "method": method,
            "service": service,
            "seq": int(seq),
            "t": t,
            "position": p,
            "velocity": v,
            "acceleration": a,
        },
        default=json_default,
        option=_OPTS,
    )
